"""The ``aqm`` command: one entry point, one module per group of verbs.

Each verb module defines ``add_arguments(parser, verb)`` and ``run(args) -> int``
(``args.verb`` says which verb; ``args.argv`` is the command line after ``aqm``).
Only the module of the verb being run is imported, so ``aqm design`` does not pay
for matplotlib or rclpy.  A refused input (:class:`aqm_common.params.ParameterError`)
is one line on stderr and exit status 2; :func:`main` returns the status (also for
argparse's own refusals and ``--help``), so it can be called in-process.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

# the design's linear algebra is on matrices of at most a few hundred rows: one BLAS
# thread is as fast on an idle machine and does not spin against the other processes
# on a loaded one (docs/performance.md); set before numpy is imported, a user's own
# setting wins, and the node processes `aqm run` starts inherit it
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

#: verb -> (module, one-line help)
VERBS = {
    "design": ("aqm_bringup.cli_design", "PID gains at the certified optimum of the stable region"),
    "region": ("aqm_bringup.cli_design", "stable polygon(s) in the (r2, r0) plane for a fixed r1"),
    "evaluate": ("aqm_bringup.cli_design", "Psi, spectral abscissa and stability at one point"),
    "plot": ("aqm_bringup.cli_design", "the paper's analysis figures (g(w), min Psi vs r1, region)"),
    "simulate": ("aqm_bringup.cli_loop", "closed loop in-process (plant model + control law), metrics"),
    "run": ("aqm_bringup.cli_loop", "closed loop over ROS: three nodes, MCAP recording, metrics, plots"),
    "compare": ("aqm_bringup.compare", "the seed's comparison: controllers x plants x seeds, table, figures, docs"),
    "calibrate": ("aqm_bringup.calibrate", "the plant's gain, delay and noise measured in closed loop: "
                  "calibration file, Bode figure"),
    "validate": ("aqm_bringup.validate", "fluid and per-flow models against packet-level TCP: table, figures, docs"),
}


class Parser(argparse.ArgumentParser):
    """argparse with the project's refusal form and ROS's numbers as values.

    - A refused command line is one line on stderr (``error: ...``, with a pointer
      to ``aqm VERB --help``) and exit status 2, like every other refusal.
    - A value that starts with ``-`` and is a number in any form ROS reads
      (``-1e+16``, ``-.5``, ``-inf``, ``-.nan``, ``-0x10``) is a value, not an
      unknown option (argparse 3.11 takes only ``-1`` and ``-1.5`` for numbers; no
      ``aqm`` option looks like a number, so this cannot hide one).
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d|\.\d|\.?inf|\.?nan|0x)", re.IGNORECASE)   # argparse's own hook (private)

    def error(self, message: str):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``selected``'s module is imported (all of them if None)."""
    parser = Parser(prog="aqm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for verb, (module, text) in VERBS.items():
        p = sub.add_parser(verb, help=text, description=text)
        if selected is None or verb == selected:
            importlib.import_module(module).add_arguments(p, verb)
    return parser


def main(argv: list[str] | None = None) -> int:
    from aqm_common.params import ParameterError

    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if a in VERBS), None)
    try:
        args = build_parser(selected).parse_args(argv)
    except SystemExit as exc:          # argparse: --help (0) or a refused command line (2)
        return exc.code if isinstance(exc.code, int) else 2
    args.argv = argv
    module = importlib.import_module(VERBS[args.verb][0])
    try:
        return int(module.run(args) or 0)
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
