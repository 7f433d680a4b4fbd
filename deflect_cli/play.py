"""Joint play (backlash, lost motion): which side of its play a joint sits on, from its encoder.

Role: the joint model's second term after the compliance. A geared joint's output lags its
motor by up to its play b, on the side the joint last moved towards, so

    θeff = θref + c·g(θref) + b·s(t),     s ∈ [−1, 1]

with s the *side*: +1 after a move in the positive direction, −1 after a negative one, in
between while the joint travels through its play. ``robot.backlash.JOINT`` is b (rad);
:mod:`deflect_cli.calibration` fits it, :func:`deflect_cli.pipeline.run.model_mean` adds it.

The side is the Prandtl play operator on the encoder angle (the standard hysteresis element:
Krasnosel'skii and Pokrovskii, *Systems with Hysteresis*, 1989): y follows x = θref with a dead
band of half-width r, y ← min(x + r, max(x − r, y)), and s = (x − y)/r. It needs no velocity
estimate (an encoder's noise is far below r, so a joint at rest keeps its side) and turns the
side over a travel of 2r, not at one noisy sign change. Hand-written: a ten-line loop over the
ticks that no library offers in this form; at one tick per row it costs ~1 µs a tick.

Conventions: angles in rad, (T, m) tick-major as the reference table; a NaN angle (joint absent
at that tick) keeps the operator's state and gives the last side. Until a joint's first move of
at least r its side is unknown (whichever way it moved before the recording): s = 0 there, and
the calibration fits that stretch's offset as a nuisance.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: half-width r of the play operator's dead band (rad): the side turns over 2r of travel
TRAVEL_RAD = float(np.radians(0.5))


def side(theta: FloatArray, travel: float = TRAVEL_RAD) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The side s ∈ [−1, 1] (T, m) of each joint's play at each tick, from θref (T, m), and
    where it is known (T, m): from the tick a joint has first moved by ``travel`` in one
    direction; before that (the side the joint was left on before the recording) s is 0."""
    x = np.asarray(theta, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"'theta' must have shape (T, m), got {x.shape}")
    if not travel > 0:
        raise ValueError(f"'travel' must be > 0, got {travel!r}")
    T, m = x.shape
    out = np.zeros((T, m))
    known = np.zeros((T, m), dtype=np.bool_)
    # unwrap each joint's finite samples so that a continuous joint crossing ±π keeps its side
    xu = x.copy()
    for j in range(m):
        ok = np.isfinite(x[:, j])
        if ok.any():
            xu[ok, j] = np.unwrap(x[ok, j])
    y = np.full(m, np.nan)
    s = np.zeros(m)
    settled = np.zeros(m, dtype=np.bool_)
    with np.errstate(invalid="ignore"):
        for t in range(T):
            xt = xu[t]
            ok = np.isfinite(xt)
            first = ok & np.isnan(y)
            y[first] = xt[first]
            yt = np.minimum(xt + travel, np.maximum(xt - travel, y))
            y = np.where(ok, yt, y)
            # on the edge of the band s is ±1 up to rounding (x − (x − r) is not always r)
            s = np.where(ok, np.clip((xt - y) / travel, -1.0, 1.0), s)
            settled |= ok & (np.abs(s) >= 1.0 - 1e-9)
            out[t] = np.where(settled, s, 0.0)
            known[t] = settled
    return out, known
