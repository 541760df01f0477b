"""The mutants argued equivalent in docs/testing.md: tests/mutate.py skips them (`--all`
runs them too), so a run spends its time on the mutants a test can tell apart.

module -> [(the mutated line's text, stripped; the mutant's description; which of the
mutants with that text and description it is, 1-based, 0 for every one; why)]. The
text, not the line number, names a line, so an edit elsewhere keeps the entry; an
entry that matches no mutant is reported as stale, and an edit of the line itself
makes its mutants run again.
"""

_MASKED = "a placeholder of an inactive slot, masked before use"
_ARGMAX = "a term common to every rule's log posterior: the argmax is the same"
_AXIS = "axis=-1 -> axis=1 on an array of two axes"
_PICKED = "the value a where discards"
_BAR = "only what the progress bar shows"

EQUIVALENT = {
    "plants_jax/integrate.py": [
        (
            "_A = (0.0, 0.5, 0.5, 1.0)",
            "0.0 -> 1.0",
            0,
            "the first RK4 stage multiplies it by k_prev = 0",
        ),
    ],
    "gcjax/_adapt.py": [
        ("denom = 1.0 + dt * jnp.sum(psi * Gpsi, axis=-1)  # [R]", "drop USub", 0, _AXIS),
    ],
    "gcjax/g_controller.py": [
        (
            "clean = tuple(jnp.where(ok, x, 0.0) for x in read)",
            "0.0 -> 1.0",
            0,
            "_hold discards the step computed on the placeholder",
        ),
        (
            "overflow=s8.overflow & first,",
            "BitAnd -> BitOr",
            0,
            "on the step with no rule before it every slot is inactive and canonical",
        ),
    ],
    "gcjax/pid.py": [
        ("fdt = jnp.asarray(0.0).dtype", "0.0 -> 1.0", 0, "the same dtype"),
        ("e = jnp.where(bad, 0.0, obs.e)", "0.0 -> 1.0", 0, "hold discards that branch"),
        ("edot = jnp.where(bad, 0.0, obs.edot)", "0.0 -> 1.0", 0, "hold discards that branch"),
    ],
    "gcjax/_linalg.py": [
        ("a_safe = jnp.where(mask, a, 0.0)", "0.0 -> 1.0", 0, _PICKED),
        ("top = jnp.where(any_, top, 0.0)", "0.0 -> 1.0", 0, _PICKED),
        ("s_safe = jnp.where(any_, s, 1.0)", "1.0 -> 2.0", 0, _PICKED),
    ],
    "gcjax/_rules.py": [
        ("bad_omega = act & ~jnp.all(jnp.isfinite(state.omega), axis=-1)", "drop USub", 0, _AXIS),
        ("m = jnp.where(act, m, 0.0)", "0.0 -> 1.0", 0, _MASKED),
        (
            "lam_value = jnp.where(pos, fire / jnp.where(pos, total, 1.0), 0.0)",
            "0.0 -> 1.0",
            0,
            _PICKED,
        ),
        (
            "lam_value = jnp.where(pos, fire / jnp.where(pos, total, 1.0), 0.0)",
            "1.0 -> 2.0",
            0,
            _PICKED,
        ),
        (
            "m_min = jax.lax.stop_gradient(jnp.where(any_, m_min, 0.0))",
            "0.0 -> 1.0",
            0,
            "multiplied by an all-zero w",
        ),
        (
            "w = jnp.where(act, jnp.exp(-jnp.where(act, m - m_min, 0.0)), 0.0)",
            "0.0 -> 1.0",
            2,
            "the exponent of an inactive slot, zeroed by the outer where",
        ),
        ("return w / jnp.where(any_, jnp.sum(w), 1.0)", "1.0 -> 2.0", 0, "divides an all-zero w"),
        ("LOG_2PI = math.log(2.0 * math.pi)", "Mult -> Div", 0, _ARGMAX),
    ],
    "gcjax/_structure.py": [
        ("count = jnp.where(act, state.count, 1.0)", "1.0 -> 2.0", 0, _MASKED),
        ("total_n = jnp.sum(jnp.where(act, state.count, 0.0))", "0.0 -> 1.0", 0, _ARGMAX),
        (
            "total_n = jnp.where(any_act, total_n, 1.0)",
            "where(c, a, b) -> where(c, b, a)",
            0,
            _ARGMAX,
        ),
        ("total_n = jnp.where(any_act, total_n, 1.0)", "1.0 -> 2.0", 0, _ARGMAX),
        (
            "log_post = -0.5 * (LOG_2PI + logv) - m + jnp.log(count / total_n)",
            "Div -> Mult",
            0,
            _ARGMAX,
        ),
        (
            "logv_new = jnp.where(first, -k * jnp.log(params.k_fs), logv_new)",
            "where(c, a, b) -> where(c, b, a)",
            0,
            "the grown slot's cached log-volume, read by nothing on a step that grew",
        ),
        (
            "logv_new = jnp.where(first, -k * jnp.log(params.k_fs), logv_new)",
            "Mult -> Div",
            0,
            "the grown slot's cached log-volume, read by nothing on a step that grew",
        ),
        (
            "logv_new = jnp.where(first, -k * jnp.log(params.k_fs), logv_new)",
            "drop USub",
            0,
            "the grown slot's cached log-volume, read by nothing on a step that grew",
        ),
        (
            "share = jnp.exp(jnp.where(act, wlog, 0.0) - masked_logsumexp(wlog, act))",
            "0.0 -> 1.0",
            0,
            _MASKED,
        ),
        (
            "size = jnp.sum(jnp.abs(jnp.where(act[:, None], state.omega, 0.0)), axis=-1)",
            "0.0 -> 1.0",
            0,
            _MASKED,
        ),
        (
            "size = jnp.sum(jnp.abs(jnp.where(act[:, None], state.omega, 0.0)), axis=-1)",
            "drop USub",
            0,
            _AXIS,
        ),
        (
            "utility = state.count / jnp.maximum(age, 1.0)",
            "1.0 -> 2.0",
            0,
            "a rule's age is 1 only on the step it grew, where ERS frees nothing",
        ),
        (
            "L = jnp.where(act[:, None, None], s8.L, jnp.sqrt(params.k_fs) * eye[None])",
            "Mult -> Div",
            0,
            _MASKED,
        ),
        ("center = jnp.where(act[:, None], state.center, 0.0)", "0.0 -> 1.0", 0, _MASKED),
        ("omega = jnp.where(act[:, None], state.omega, 0.0)", "0.0 -> 1.0", 0, _MASKED),
        ("S = jnp.min(S_l, axis=-1)", "drop USub", 0, _AXIS),
    ],
    "gcjax/metrics.py": [
        ("same = jnp.all(y == y[-1:], axis=-1)", "drop USub", 1, _AXIS),
        (
            "return t[jnp.minimum(last + 1, y.shape[0] - 1)]",
            "Sub -> Add",
            0,
            "a bound that never binds, or binds at n, which the clamped gather reads as n - 1",
        ),
        (
            "nxt = jnp.minimum(last + 1, n - 1)",
            "Sub -> Add",
            0,
            "a bound that never binds, or binds at n, which the clamped gather reads as n - 1",
        ),
        (
            "return n_rules[jnp.clip(idx, 0, t.shape[0] - 1)]",
            "Sub -> Add",
            0,
            "a bound that never binds, or binds at n, which the clamped gather reads as n - 1",
        ),
        (
            "ok = (i > 0) & (dy != 0)",
            "BitAnd -> BitOr",
            0,
            "at i = 0, dy = 0; at i > 0, dy != 0: the two halves agree",
        ),
        (
            "ok = (i > 0) & (dy != 0)",
            "Gt -> GtE",
            0,
            "at i = 0, dy = 0; at i > 0, dy != 0: the two halves agree",
        ),
        (
            "frac = jnp.where(ok, (level - y[j]) / jnp.where(ok, dy, 1.0), 1.0)",
            "1.0 -> 2.0",
            0,
            "a divisor placeholder the where discards, or the fraction with no interval",
        ),
        (
            "frac = jnp.where(ok, (err[last] - band) / jnp.where(ok, de, 1.0), 1.0)",
            "1.0 -> 2.0",
            0,
            "a divisor placeholder the where discards, or a fraction clipped or replaced next",
        ),
        (
            "t_cross = t[j] + jnp.clip(frac, 0.0, 1.0) * (t[i] - t[j])",
            "clip(x, ...) -> x",
            0,
            "the fraction lies in [0, 1] already",
        ),
        (
            "t_cross = t[j] + jnp.clip(frac, 0.0, 1.0) * (t[i] - t[j])",
            "1.0 -> 2.0",
            0,
            "the fraction lies in [0, 1] already",
        ),
        (
            "frac = jnp.where(jnp.isfinite(frac), jnp.clip(frac, 0.0, 1.0), 1.0)",
            "clip(x, ...) -> x",
            0,
            "the fraction lies in [0, 1] already",
        ),
        (
            "frac = jnp.where(jnp.isfinite(frac), jnp.clip(frac, 0.0, 1.0), 1.0)",
            "1.0 -> 2.0",
            2,
            "the fraction lies in [0, 1] already",
        ),
        (
            "ok = de > 0",
            "Gt -> GtE",
            0,
            "de = 0 only at the last sample, where the result is the same whatever the fraction",
        ),
    ],
    "plants_jax/wind.py": [
        ("gust_direction=(1.0, 0.0, 0.0),", "1.0 -> 2.0", 0, "normalised to the same unit vector"),
        (
            "direction: ArrayLike | tuple[float, ...] = (1.0, 0.0, 0.0),",
            "1.0 -> 2.0",
            0,
            "normalised to the same unit vector",
        ),
        ("dtype = jnp.asarray(0.0).dtype", "0.0 -> 1.0", 0, "the same dtype"),
        (
            "return 0.5 * (1.0 - jnp.cos(jnp.pi * jnp.clip(x, 0.0, 1.0)))",
            "0.5 -> -0.5",
            0,
            "gust_factor is the product of two ramps: the signs cancel",
        ),
        ("small = x < 1.0", "Lt -> LtE", 0, "both branches are accurate to rounding there"),
        ("small = x < 1.0", "1.0 -> 2.0", 0, "both branches are accurate to rounding there"),
        (
            "xs = jnp.where(small, x, 0.0)",
            "0.0 -> 1.0",
            0,
            "an input of the branch a where discards",
        ),
        (
            "xl = jnp.where(small, 1.0, x)",
            "1.0 -> 2.0",
            0,
            "an input of the branch a where discards",
        ),
    ],
    "sweeps/execution.py": [
        (
            "chunk_delay: float = 0.0,",
            "0.0 -> 1.0",
            0,
            "a test hook's default: a sleep between chunks changes no result",
        ),
        (
            "segment_delay: float = 0.0,",
            "0.0 -> 1.0",
            0,
            "a test hook's default: a sleep between segments changes no result",
        ),
    ],
    "sweeps/chunk_loop.py": [
        ("if jax.process_count() > 1:", "Gt -> GtE", 0, "the barrier with one process is a no-op"),
        (
            'info["segments_run"], chunk_rows, segments, time.perf_counter() - t_run',
            "Sub -> Add",
            0,
            _BAR,
        ),
    ],
}
