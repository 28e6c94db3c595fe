"""Text forms of a design: its table rows, the table, a one-line summary (pure)."""

from __future__ import annotations

from typing import Any, Mapping

from aqm_common.text import fmt, key_value_table


def design_rows(d: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The rows of a design's table.

    Parameters
    ----------
    d : mapping
        ``DesignResult.to_dict()``, or the tuner's published form.

    Returns
    -------
    list of (label, text)
    """
    op, r, g, m = d["operating_point"], d["r"], d["gains"], d["margins"]
    lim = d.get("psi_limit")
    lim = None if lim == "none" else lim
    return [
        ("operating point", f"R0 = {fmt(op['R0'], '.6g')} s   W0 = {fmt(op['W0'], '.6g')} packets   "
                            f"p0 = {fmt(op['p0'], '.6g')}   K = {fmt(op['K'], '.6g')}"),
        ("r1 range", f"[{fmt(d['r1_range'][0], '.6f')}, {fmt(d['r1_range'][1], '.6f')}]"),
        ("optimum r", f"r0 = {r['r0']:.6f}   r1 = {r['r1']:.6f}   r2 = {r['r2']:.6f}"),
        ("gains", f"Kp = {g['Kp']:.6e}   Ki = {g['Ki']:.6e}   Kd = {g['Kd']:.6e}"),
        ("Psi", f"{d['psi']:.8g}  (peak at w = {fmt(d['psi_peak_omega'], '.5g')} rad/s; "
                + (f"limit w -> inf {fmt(lim, '.5g')})" if lim is not None
                   else "digital loop: band ends at pi/T)")),
        ("certificate", f"spectral abscissa {d['spectral_abscissa']:.6g} 1/s, "
                        f"Nyquist count {int(d['unstable_roots'])} unstable roots: "
                        + ("STABLE" if d["stable"] else "NOT STABLE")),
        ("margins", _margins_text(m)),
    ] + _plant_rows(d) + _decay_rows(d)


def _margins_text(m: Mapping[str, Any]) -> str:
    return (f"gain {fmt(m['gain_margin'], '.4g')} ({fmt(m['gain_margin_db'], '.3g')} dB)   "
            f"phase {fmt(m['phase_margin'], '.4g')} deg   delay {fmt(m['delay_margin'], '.4g')} s")


def _plant_rows(d: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The calibration, the noise term, the filter chosen and the fluid model's certificate
    (rows only where the design has them)."""
    rows = []
    cal = d.get("calibration") or {}
    if cal.get("calibrated"):
        rows.append(("calibration", f"gain factor {fmt(cal['gain_factor'], '.6g')} (K = "
                                    f"{fmt(cal.get('K'), '.6g')})   extra delay "
                                    f"{fmt(cal['extra_delay'], '.6g')} s: certified on this model"))
    noise = d.get("noise_rms")
    if isinstance(noise, (int, float)) and noise > 0:
        rows.append(("cost", f"{fmt(d['cost'], '.8g')} = Psi + noise term "
                             f"{fmt(d['noise_term'], '.5g')} (noise {fmt(noise, 'g')} packets rms, "
                             f"weight {fmt(d.get('noise_weight'), 'g')}): p rms from the noise "
                             f"{fmt(d['p_noise_rms'], '.4g')}"))
    gain = d.get("noise_gain")
    if isinstance(gain, (int, float)) and gain == gain:
        rows.append(("noise gain", f"{fmt(gain, '.5g')} /packet: rms of p per packet rms of the "
                                   "queue samples' jumps (H2 norm of C S over the band)"))
    filt = d.get("derivative_filter")
    if isinstance(filt, Mapping):
        rng = filt.get("range") or [None, None]
        rows.append(("derivative filter", f"Tf = {fmt(filt.get('chosen'), '.5g')} s chosen in "
                                          f"[{fmt(rng[0], 'g')}, {fmt(rng[1], 'g')}] s "
                                          f"({filt.get('designs')} designs)"))
    fl = d.get("fluid")
    if isinstance(fl, Mapping):
        rows.append(("fluid model", f"Psi {fmt(fl['psi'], '.6g')}   spectral abscissa "
                                    f"{fmt(fl['spectral_abscissa'], '.6g')} 1/s: "
                                    + ("STABLE" if fl["stable"] else "NOT STABLE")
                                    + "   " + _margins_text(fl["margins"])))
    return rows


def _decay_rows(d: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows = []
    sigma = d.get("decay")
    if isinstance(sigma, (int, float)) and sigma > 0:
        met = d.get("decay_met")
        rows.append(("decay", f"every root left of Re s = -{fmt(sigma, '.6g')} 1/s: "
                              + ("MET" if met in (True, 1.0) else "NOT MET")
                              + f" ({int(d.get('decay_roots', -1))} roots right of it)"))
    for net in d.get("decay_networks") or []:
        ok = net["decay_roots"] == 0
        rows.append((f"on N={fmt(net['N'], 'g')} C={fmt(net['C'], 'g')} Tp={fmt(net['Tp'], 'g')}",
                     f"spectral abscissa {fmt(net['spectral_abscissa'], '.6g')} 1/s: decay "
                     + ("MET" if ok else "NOT MET") + f" ({net['decay_roots']} roots right of it)"))
    md = d.get("max_decay")
    if isinstance(md, (int, float)):
        r = d.get("max_decay_r") or {}
        where = (f" at r = ({fmt(r.get('r0'), '.6g')}, {fmt(r.get('r1'), '.6g')}, "
                 f"{fmt(r.get('r2'), '.6g')})") if isinstance(r, Mapping) and r else ""
        rows.append(("max decay", f"{fmt(md, '.6g')} 1/s, the best decay rate of any PID "
                                  f"({d.get('max_decay_method', '')}{where})"))
    return rows


def design_table(d: Mapping[str, Any]) -> str:
    """The tuning table of a design, with the time it took.

    Parameters
    ----------
    d : mapping
        As :func:`design_rows`; a ``seconds`` key (``DesignResult.to_dict()`` has
        it) adds the row "design time".

    Returns
    -------
    str
        One line a row: the padded label, then its text (no final newline).
    """
    rows = design_rows(d)
    if "seconds" in d:
        rows.append(("design time", f"{d['seconds']:.3f} s"))
    return key_value_table(rows)


def design_summary(d: Mapping[str, Any]) -> str:
    """One line: the gains, Psi and the certificate.

    Parameters
    ----------
    d : mapping
        As :func:`design_rows` (its gains, p0, Psi and spectral abscissa are read).

    Returns
    -------
    str
        ``Kp=... Ki=... Kd=... p0=... Psi=... abscissa=.../s`` (no newline).
    """
    g = d["gains"]
    return (f"Kp={g['Kp']:.6g} Ki={g['Ki']:.6g} Kd={g['Kd']:.6g} p0={d['operating_point']['p0']:.6g} "
            f"Psi={d['psi']:.6g} abscissa={d['spectral_abscissa']:.4g}/s")
