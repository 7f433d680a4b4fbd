"""Refactors keep results: the same recording, config and seed give the same estimate.csv.

The pin (``golden_estimate.npz``, the columns below; until fe2012e2… the sha256 of their CSV
text) must hold through any change that claims not to alter results. A change that alters
results on purpose (new defaults, a new sampler, regenerated sample logs) pins again in the
same commit (``python -m tests.test_golden``) and says why, here:

* 377582a5…: before the architecture change (sensor kinds as a registry); unchanged by it.
* 214e3812…: the compiled kernels keep NaN/inf semantics (fast-math without ``nnan``/``ninf``),
  so a joint missing from a message no longer poisons the others; LLVM's freedom to assume
  finite values had changed the last bits of some operations.
* f5de1694…: the accuracy changes: offline VQF as the default attitude stage, observations
  interpolated at the ticks, the offset state's deflection model (compliance errors in the
  particles, the encoders as its prior, tempered first tick, unresolved joints held at μ), and
  the von Mises sampler with exact tails.
* a596a463…: the defaults measured again (κw = κv = 1e5, λ = −3000, 5 mm markers), the
  sample configs on those defaults (offline VQF, a 2 mm marker), the rest-tilt correction, the
  compliance errors' jitter at 2 % per tick, and the sample logs regenerated with the
  simulator's realistic defaults (BMI088 noise, 5° bends, per-joint compliance, joint play).
* 1e7d1145…: the weights' exp vectorised (fastmath.exp, within 0.9 ulp of e^x) and the von
  Mises term as −2κ sin²(d/2) (the sine polynomial only): last bits only, the same resampling
  throughout (angles within 9e-16 rad of the previous pin's, ESS within 7e-13, log-evidence
  within 4e-15).
* 3b4b702a…: an interpolated stream is missing at a tick whose next sample is missing (a
  dropout), no longer the latest sample held for up to ``max_age``: a held marker on a moving
  arm had collapsed the particle cloud at a dropout's start.
* 65ae6779…: the link's acceleration, predicted from θref, taken out of the IMUs'
  accelerometers before the attitude stage (``imu.NAME.motion_compensation``, default on).
* a39bf2c9…: the compliance errors move by the Liu–West kernel (h = 0.1 of the cloud's
  spread, a growth of 0.2 % per tick, a walk of 0.5 % of the prior) instead of a jitter of 2 %
  of the prior per tick (filterloop.rejuvenate).
* bc240867…: the same code in a fresh install (numba 0.68.1 with llvmlite 0.50, numpy 2.4.6,
  scipy 1.17.1, vqf 2.1.2, pin 4.1.0): the versions now pinned in constraints.txt, which
  ``make install`` uses, so that a new release cannot move the pin unseen.
* f1b1727b…: the encoders smoothed in the offset state's centre (``reference.smooth_s``,
  default 0.2 s); with ``reference.smooth_s = 0`` the code gives bc240867… still (the
  Savitzky–Golay filter moved from attitude/motion.py to smoothing.py unchanged).
* fe2012e2…: the estimate's per-tick deviation from its posture-dependent part smoothed
  (``filter.smooth_s``, default 1 s); with ``filter.smooth_s = 0`` the code gives f1b1727b…
  still.
* golden_estimate.npz (was fe2012e2…): the same code; the pin became the values, within
  1e-11 (ESS and log-evidence 1e-9), instead of their text's hash, because the last bits depend
  on the machine: OpenBLAS chooses its kernels by CPU (DYNAMIC_ARCH), and the attitude stage's
  and the smoothing's matrix products follow. On a Zen 3 machine the hash was 1176bfa4…, where
  the earlier pins' machine gave fe2012e2…; there, OpenBLAS's Prescott kernels instead of its
  Zen ones moved the angles by up to 2.7e-15 rad, ESS by 2.5e-11, the log-evidence by 3.4e-13
  (numba's code for another CPU, and numpy without its AVX2 loops, by nothing). A change of
  one particle's ancestor at one tick moves the estimate by far more than these tolerances.
* golden_estimate.npz, 2026-12-25: the static errors' forgetting goes towards their prior
  (filterloop.rejuvenate: N(ē, v)^λ · prior^(1 − λ)) instead of growing the cloud's spread
  about its own mean.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from deflect_cli import pipeline
from deflect_cli.config import load_config

from .conftest import ROOT

# the columns estimate.csv had when the pin was taken (later columns are not pinned)
PINNED_COLUMNS = ["stamp_ns", "t"]
for _j in ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint"):
    PINNED_COLUMNS += [_j, f"{_j}_lo", f"{_j}_hi", f"{_j}_ref"]
PINNED_COLUMNS += ["grasp_point_x", "grasp_point_y", "grasp_point_z", "ess",
                   "log_evidence_step"]
PIN = Path(__file__).with_name("golden_estimate.npz")
#: how far a machine's last bits may move a value (see above); angles, positions, times: 1e-11
TOLERANCE = {"ess": 1e-9, "log_evidence_step": 1e-9}


def _estimate() -> pd.DataFrame:
    cfg = load_config(ROOT / "configs" / "arm4_imu_ee.toml",
                      ["report.plots=false", "filter.particles=256", "filter.seed=3"])
    return pipeline.run(cfg, ROOT / "sample_logs" / "arm4.mcap").estimate


def test_estimate_equals_the_pinned_one():
    est = _estimate()
    assert len(est) == 2000
    with np.load(PIN) as pin:
        assert sorted(pin.files) == sorted(PINNED_COLUMNS)
        np.testing.assert_array_equal(est["stamp_ns"].to_numpy(), pin["stamp_ns"])
        for c in PINNED_COLUMNS[1:]:
            np.testing.assert_allclose(est[c].to_numpy(), pin[c], rtol=0,
                                       atol=TOLERANCE.get(c, 1e-11), err_msg=c)


if __name__ == "__main__":  # pin again: python -m tests.test_golden
    e = _estimate()
    np.savez_compressed(PIN, **{c: e[c].to_numpy() for c in PINNED_COLUMNS})
    print(f"pinned {len(e)} rows of {len(PINNED_COLUMNS)} columns in {PIN}")
