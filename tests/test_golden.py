"""Refactors keep results: the same recording, config and seed give the same estimate.csv.

The hash must stay equal through any change that claims not to alter results. A change that
alters results on purpose (new defaults, a new sampler, regenerated sample logs) updates it in
the same commit and says why, here:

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
"""

from __future__ import annotations

import hashlib

from deflect_cli import pipeline
from deflect_cli.config import load_config

from .conftest import ROOT

# the columns estimate.csv had when the pin was taken (later columns are not pinned)
PINNED_COLUMNS = ["stamp_ns", "t"]
for _j in ("link1_yaw_joint", "link2_pitch_joint", "link3_pitch_joint", "link4_pitch_joint"):
    PINNED_COLUMNS += [_j, f"{_j}_lo", f"{_j}_hi", f"{_j}_ref"]
PINNED_COLUMNS += ["grasp_point_x", "grasp_point_y", "grasp_point_z", "ess",
                   "log_evidence_step"]
PINNED_SHA256 = "fe2012e2e33d7b72ebb6a9094cef5f68935f96e723c99bccb6de0c66553f1c5d"


def test_estimate_is_bit_identical_to_the_pinned_one():
    cfg = load_config(ROOT / "configs" / "arm4_imu_ee.toml",
                      ["report.plots=false", "filter.particles=256", "filter.seed=3"])
    out = pipeline.run(cfg, ROOT / "sample_logs" / "arm4.mcap")
    text = out.estimate[PINNED_COLUMNS].to_csv(index=False, float_format="%.17g")
    assert len(out.estimate) == 2000
    assert hashlib.sha256(text.encode()).hexdigest() == PINNED_SHA256
