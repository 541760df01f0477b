"""The altitude reference presets (id -> `gcjax.references.make_reference` fields, in m):
the paper's flapping-MAV table and the learning study's training and held-out sets. They
live beside the plants that track an altitude (the flapping MAV, the vertical mass),
whose registry entries carry them; pass as `make_reference(id, presets=REFERENCES)`.
"""

# The paper's "customised" signal is not given; this one is fixed and kept: a 2.5 s
# ramp to 2 m (rise time about 2 s, as in the paper's table), a hold, a descent to
# 1 m, a hold, a climb to 1.5 m, a slow descent to 0 m and a final hold.
CUSTOM_KNOTS_T = (0.0, 2.5, 20.0, 30.0, 50.0, 60.0, 85.0, 100.0)
CUSTOM_KNOTS_R = (0.0, 2.0, 2.0, 1.0, 1.0, 1.5, 0.0, 0.0)


def _sq(freq, amp, offset=0.0):
    return dict(kind="square", freq=freq, amp=amp, offset=offset)


#: The paper's BIFW MAV set (ids as in shared/paper/bifw_table.csv).
BIFW = {
    "const10": dict(kind="step", offset=10.0),
    "step_5_10": dict(kind="step", t1=0.0, a1=5.0, t2=20.0, a2=5.0),
    "step_0_10": dict(kind="step", t1=20.0, a1=10.0, t2=20.0, a2=0.0),
    "step_m5_5": dict(kind="step", t1=0.0, a1=-5.0, t2=20.0, a2=10.0),
    "sq01_a1": _sq(0.1, 1.0),
    "sq01_a4": _sq(0.1, 4.0),
    "sq01_a10": _sq(0.1, 10.0),
    "sq1_a1": _sq(1.0, 1.0),
    "sq1_a4": _sq(1.0, 4.0),
    "custom": dict(kind="pwl", knots_t=CUSTOM_KNOTS_T, knots_r=CUSTOM_KNOTS_R),
    "saw1": dict(kind="saw", freq=1.0, amp=1.0),
    "sine1": dict(kind="sine", freq=1.0, amp=1.0),
}

#: Learning studies (sweeps ablation): references to tune on, and a held-out set fixed
#: before any tuning and never tuned on. Disjoint from each other (tested); the held-out
#: kinds include chirps and sums of sines that no training reference has. The smooth ones
#: start at 0 like the vehicle, so their RMSE measures tracking rather than a saturated
#: initial climb.
TRAIN = {
    "step_0_10": BIFW["step_0_10"],
    "sq01_a4": BIFW["sq01_a4"],
    "custom": BIFW["custom"],
    "tr_sine02_a2": dict(kind="sine", freq=0.2, amp=2.0),
    "tr_chirp_a1": dict(kind="sine", freq=0.05, chirp_rate=0.0025, amp=1.0),
}
HELDOUT = {
    "ho_chirp_a2": dict(kind="sine", freq=0.02, chirp_rate=0.004, amp=2.0),
    "ho_chirp_a1": dict(kind="sine", freq=0.1, chirp_rate=0.0015, amp=1.0),
    "ho_msine_a": dict(kind="sine", freq=0.07, amp=1.5, amp2=0.7, freq2=0.19, amp3=0.3, freq3=0.31),
    "ho_msine_b": dict(kind="sine", freq=0.05, amp=3.0, amp2=0.5, freq2=0.23),
    "ho_step_3_8": dict(kind="step", t1=0.0, a1=3.0, t2=30.0, a2=5.0),
    "ho_step_m3_1": dict(kind="step", t1=0.0, a1=-3.0, t2=50.0, a2=4.0),
    "ho_sq005_a3": _sq(0.05, 3.0),
    "ho_sq02_a2": _sq(0.2, 2.0),
}
#: A second pair, fixed before any tuning on it: the training set with a chirp that
#: saturates the actuator inside the tuning's 50 s (from about 35 s; TRAIN has none), and
#: a fresh held-out set (no id or signal of TRAIN, TRAIN_SAT or HELDOUT) with two
#: saturating chirps (from about 76 s and 83 s), a smooth chirp, sums of sines, steps and
#: a square. For the sign-carrying α law, whose held-out gain came from a saturating
#: chirp the first training set lacks (docs/learning.md).
TRAIN_SAT = {**TRAIN, "tr_chirp_a2s": dict(kind="sine", freq=0.05, chirp_rate=0.007, amp=2.0)}
HELDOUT_V2 = {
    "ho2_chirp_a15s": dict(kind="sine", freq=0.03, chirp_rate=0.004, amp=1.5),
    "ho2_chirp_a25s": dict(kind="sine", freq=0.01, chirp_rate=0.003, amp=2.5),
    "ho2_chirp_a08": dict(kind="sine", freq=0.06, chirp_rate=0.002, amp=0.8),
    "ho2_msine_c": dict(
        kind="sine", freq=0.04, amp=2.0, amp2=0.8, freq2=0.17, amp3=0.3, freq3=0.37
    ),
    "ho2_msine_d": dict(kind="sine", freq=0.11, amp=0.9, amp2=0.6, freq2=0.26),
    "ho2_step_2_7": dict(kind="step", t1=0.0, a1=2.0, t2=35.0, a2=5.0),
    "ho2_step_m4_2": dict(kind="step", t1=0.0, a1=-4.0, t2=45.0, a2=6.0),
    "ho2_sq008_a15": _sq(0.08, 1.5),
}
BIFW_REFERENCES = tuple(BIFW)
TRAIN_REFERENCES = tuple(TRAIN)
HELDOUT_REFERENCES = tuple(HELDOUT)
TRAIN_SAT_REFERENCES = tuple(TRAIN_SAT)
HELDOUT_V2_REFERENCES = tuple(HELDOUT_V2)
REFERENCES = {**BIFW, **TRAIN, **HELDOUT, **TRAIN_SAT, **HELDOUT_V2}

__all__ = [
    "CUSTOM_KNOTS_T",
    "CUSTOM_KNOTS_R",
    "BIFW",
    "TRAIN",
    "HELDOUT",
    "TRAIN_SAT",
    "HELDOUT_V2",
    "BIFW_REFERENCES",
    "TRAIN_REFERENCES",
    "HELDOUT_REFERENCES",
    "TRAIN_SAT_REFERENCES",
    "HELDOUT_V2_REFERENCES",
    "REFERENCES",
]
