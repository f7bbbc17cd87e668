"""Buzz at rest: how much a joint hums while its reference stands still.

Per axis, over the samples "at rest" (the position reference unchanged for at least
:data:`app.core.analysis.signals.REST_AFTER_S` = 1 s), in runs of consecutive samples:

* ``sign_flips_per_s``: changes of sign of the motor duty between consecutive non-zero
  samples, per second at rest.  A loop that holds still with a steady (gravity) duty
  flips 0 times; a limit cycle flips twice per period; noise-driven chatter many times.
* ``duty_rms_permille``: RMS of the duty about its mean of each run (the alternating
  part, in permille of full scale); ``duty_mean_permille``: the mean over the runs.
* ``joint_p2p_counts``: peak-to-peak of the joint angle within a run, in encoder counts
  (2 pi / 1024 rad), median over the runs; ``joint_p2p_max_counts`` the largest run.

:func:`step_buzz_metrics` gives the same numbers for one scripted step test (its record
after the step) under ``buzz_*`` keys, for the step test's metrics.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.analysis.signals import ENCODER_COUNTS_PER_REV, REST_AFTER_S, SessionSignals, rest_mask, runs

#: shortest run at rest that counts (s): the p2p of a few samples says nothing
MIN_RUN_S = 0.3
COUNT_RAD = 2.0 * math.pi / ENCODER_COUNTS_PER_REV


def buzz_metrics(duty_permille: np.ndarray, theta_rad: np.ndarray, rest: np.ndarray, fs_hz: float) -> dict:
    """Buzz numbers of one axis over the True runs of ``rest`` (see the module docstring).

    Every value is ``nan`` (``rest_s`` 0) when no run at rest is at least :data:`MIN_RUN_S` long.
    """
    duty = np.asarray(duty_permille, float)
    theta = np.asarray(theta_rad, float)
    ok = np.asarray(rest, bool) & np.isfinite(duty) & np.isfinite(theta)
    flips = 0
    n_total = 0
    sq = 0.0
    dsum = 0.0
    p2p: list[float] = []
    min_n = max(3, int(round(MIN_RUN_S * fs_hz)))
    for a, b in runs(ok):
        if b - a < min_n:
            continue
        d = duty[a:b]
        nz = np.sign(d[d != 0])
        flips += int(np.count_nonzero(nz[1:] != nz[:-1]))
        sq += float(np.sum((d - d.mean()) ** 2))
        dsum += float(d.sum())
        n_total += b - a
        p2p.append(float(np.ptp(theta[a:b])) / COUNT_RAD)
    if not n_total:
        nan = math.nan
        return {"rest_s": 0.0, "rest_runs": 0, "sign_flips_per_s": nan, "duty_rms_permille": nan,
                "duty_mean_permille": nan, "joint_p2p_counts": nan, "joint_p2p_max_counts": nan}
    seconds = n_total / fs_hz
    return {
        "rest_s": round(seconds, 4),
        "rest_runs": len(p2p),
        "sign_flips_per_s": flips / seconds,
        "duty_rms_permille": math.sqrt(sq / n_total),
        "duty_mean_permille": dsum / n_total,
        "joint_p2p_counts": float(np.median(p2p)),
        "joint_p2p_max_counts": float(np.max(p2p)),
    }


def axis_buzz(sig: SessionSignals, axis: str) -> dict:
    """:func:`buzz_metrics` of one axis of a session (at rest by its ``theta_ref``)."""
    return buzz_metrics(sig.axis("duty", axis), sig.axis("theta", axis), sig.rest_mask(axis), sig.fs_hz)


def step_buzz_metrics(t_s: np.ndarray, duty_permille: np.ndarray, theta_rad: np.ndarray,
                      theta_ref_rad: np.ndarray | None = None, *, rest_after_s: float = REST_AFTER_S) -> dict:
    """Buzz metrics of a scripted step test's record, as extra step-test metrics.

    ``t_s`` (time since the step, uniform), duty, joint angle and, if known, the position
    reference of the tested axis after the step.  At rest is the record from
    ``rest_after_s`` after the last reference change (without a reference: after the step).
    Keys: ``buzz_sign_flips_per_s``, ``buzz_duty_rms_permille``, ``buzz_joint_p2p_counts``
    (``nan`` when the record holds less than :data:`MIN_RUN_S` at rest).
    """
    t = np.asarray(t_s, float)
    if t.size < 2:
        raise ValueError("a step record needs at least 2 samples")
    fs = 1.0 / float(np.median(np.diff(t)))
    if theta_ref_rad is None or not np.isfinite(theta_ref_rad).any():
        rest = t >= t[0] + rest_after_s
    else:
        ref = np.asarray(theta_ref_rad, float)
        ref = np.where(np.isfinite(ref), ref, ref[np.isfinite(ref)][-1])
        rest = rest_mask(ref, fs, rest_after_s)  # the first sample counts as a change
    m = buzz_metrics(duty_permille, theta_rad, rest, fs)
    return {"buzz_sign_flips_per_s": m["sign_flips_per_s"], "buzz_duty_rms_permille": m["duty_rms_permille"],
            "buzz_joint_p2p_counts": m["joint_p2p_counts"]}
