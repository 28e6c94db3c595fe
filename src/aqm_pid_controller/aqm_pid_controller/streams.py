"""Which queue samples are the plant's: the controller's lock on one stream (pure Python).

A live controller subscribes ``queue_length``, where anyone can publish.
Issue 18 found that one stray message (another node, a stamp 10 s in the
past) wiped the PID's integral, that a stamp in the future made the next
genuine sample "backward" and reset the law, and that the lost-sample count
diffed the sequence numbers of two publishers.  :class:`StreamLock` decides,
per sample, before the law sees it:

- **one stream at a time.**  A stream is one publisher (its GID from the
  message info; ``None`` when the middleware gives none: then every message is
  one stream).  The first publisher of a valid sample is locked; samples of any
  other publisher are *foreign*: counted (``foreign_samples``), never given to
  the law, never answered.  Another publisher takes the lock only (a) when the
  locked one has sent nothing for more than :data:`SILENCE` wall seconds (it
  died or was restarted: a restart takes longer than that), or (b) while the
  locked stream has not yet delivered a sample the law accepted and the
  newcomer's sample continues the law's timeline (stamp within
  ``(t_last, t_last + stale_timeout]``) — so a stray that happens to arrive
  during a silence cannot keep the real plant out.
- **a reset needs persistence.**  Within the locked stream a sample is
  *continuous* when its stamp is in ``(t_last, t_last + stale_timeout]``
  (``t_last``: the last sample the law took).  A discontinuous one (repeated,
  backward, or more than ``stale_timeout`` ahead) is *held*: answered with the
  held p, not given to the law (``held_samples``), until :data:`CONFIRM`
  samples in a row are continuous among themselves from it; the last of them
  then goes to the law, whose guard makes it a reset (backward) or a gap
  (forward).  A continuous sample in between drops the held ones (they were
  outliers).  No single message, of this stream or another, can reset the law
  or move its time base.
- **lost samples per stream**: gaps in the publication sequence numbers of the
  locked stream only, counted from its first sample; a new lock starts a new
  count.

``judge`` returns one of :data:`ACCEPT` (give the sample to the law),
:data:`HOLD` (answer with the held p; the law does not see it),
:data:`FOREIGN` (no answer).  Invalid samples (q not a number in
``[0, q_max]``, t not finite) are the law's to count: they never lock a
stream and never move ``t_last``; from the locked stream (or before any lock)
they are :data:`ACCEPT` (the law answers them with its held p), from another
publisher :data:`FOREIGN`.
"""

from __future__ import annotations

from typing import Hashable

__all__ = ["StreamLock", "ACCEPT", "HOLD", "FOREIGN", "CONFIRM", "SILENCE"]

ACCEPT = "accept"
HOLD = "hold"
FOREIGN = "foreign"

#: consecutive continuous samples that make a discontinuity of the locked stream real
CONFIRM = 3
#: [wall s] silence of the locked publisher after which another may take the lock
SILENCE = 1.0


class StreamLock:
    """The lock on one publisher's stream of queue samples; see the module docstring.

    ``stale_timeout`` [s of stamp time]: the largest interval that is still
    continuous (the law's gap threshold).
    """

    def __init__(self, stale_timeout: float, confirm: int = CONFIRM, silence: float = SILENCE) -> None:
        if confirm < 1:
            raise ValueError(f"confirm = {confirm!r} must be at least 1")
        self.stale_timeout = stale_timeout
        self.confirm = confirm
        self.silence = silence
        #: the locked publisher (None before the first lock, or the middleware gives none)
        self.locked: Hashable = None
        self._has_lock = False
        #: the locked stream has had a sample accepted as continuous or confirmed
        self._settled = False
        self._last_arrival: float | None = None
        #: stamp [s] of the last sample the law took (None: none yet)
        self.t_last: float | None = None
        self._held_t: float | None = None
        self._held_n = 0
        self._seq_prev: int | None = None
        #: streams locked so far (1 in a run with one plant; +1 per take-over)
        self.locks = 0
        self.foreign_samples = 0
        self.held_samples = 0
        self.lost_samples = 0

    # ------------------------------------------------------------------ verdict
    def _continuous(self, t_from: float | None, t: float) -> bool:
        return t_from is None or t_from < t <= t_from + self.stale_timeout

    def _lock(self, publisher: Hashable) -> None:
        self.locked = publisher
        self._has_lock = True
        self._settled = False
        self._held_t = None
        self._held_n = 0
        self._seq_prev = None
        self.locks += 1

    def judge(self, publisher: Hashable, t: float, valid: bool, now: float,
              sequence: int | None = None) -> str:
        """The verdict on one sample: :data:`ACCEPT`, :data:`HOLD` or :data:`FOREIGN`.

        ``publisher``: the sample's publisher (any hashable; None: unknown),
        ``t`` [s] its stamp, ``valid`` whether the law would take it (q and t
        admissible), ``now`` [wall s, monotonic] its arrival, ``sequence`` its
        publication sequence number (None: not given).
        """
        if not self._has_lock or publisher != self.locked:
            if not valid:
                return ACCEPT if not self._has_lock else FOREIGN
            if self._has_lock and not self._may_take_over(t, now):
                self.foreign_samples += 1
                return FOREIGN
            self._lock(publisher)
        self._last_arrival = now
        self._count_lost(sequence)
        if not valid:
            return ACCEPT
        if self._continuous(self.t_last, t):
            self._held_t = None
            self._held_n = 0
            return self._accept(t)
        # discontinuous: needs CONFIRM samples in a row, continuous among themselves
        if self._held_n and self._continuous(self._held_t, t):
            self._held_n += 1
        else:
            self._held_n = 1
        self._held_t = t
        if self._held_n >= self.confirm:
            self._held_t = None
            self._held_n = 0
            return self._accept(t)
        self.held_samples += 1
        return HOLD

    def _accept(self, t: float) -> str:
        self.t_last = t
        self._settled = True
        return ACCEPT

    def _may_take_over(self, t: float, now: float) -> bool:
        if self._last_arrival is not None and now - self._last_arrival > self.silence:
            return True
        return not self._settled and self.t_last is not None and self._continuous(self.t_last, t)

    def _count_lost(self, sequence: int | None) -> None:
        if sequence is None:
            return
        prev = self._seq_prev
        if prev is not None and sequence > prev + 1:
            self.lost_samples += sequence - prev - 1
        self._seq_prev = sequence

    def state(self) -> dict[str, float]:
        """The counters (controller state keys, docs/interfaces.md)."""
        return {"foreign_samples": float(self.foreign_samples),
                "held_samples": float(self.held_samples), "stream_locks": float(self.locks)}
