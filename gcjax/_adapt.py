"""Learning laws of one step: consequents (Theorem 1), sliding gains α, error trend.

Steps 5, 6 and 7 of docs/controller.md.
"""

import jax.numpy as jnp


def regressor(spec, lam, xe):
    """ψ = λ ⊗ x_e as [R, n] (rule-major, the layout of ω and of G's blocks)."""
    return lam[:, None] * xe[None, :]


def g_times(spec, G, psi):
    """G ψ as [R, n] (global: one mat-vec; local: one n×n mat-vec per rule)."""
    R, n = spec.capacity, spec.n
    if spec.g_mode == "global":
        return (G @ psi.reshape(R * n)).reshape(R, n)
    return jnp.einsum("rij,rj->ri", G, psi)


def consequents(spec, G, Gpsi, omega, psi, u_arc, dt):
    """Step 5: the exact Sherman-Morrison step of Ġ = -GψψᵀG, then ω -= dt·G_new ψ·u_ARC.

    ψ is held over the step, so G_new = (G⁻¹ + dt ψψᵀ)⁻¹ stays symmetric positive
    definite; c·(Gψ)_i(Gψ)_j is exactly symmetric in floating point, so G stays
    exactly symmetric without a (G + Gᵀ)/2 (whose transposed read would keep XLA from
    updating G in place); G_new ψ = Gψ / (1 + dt ψᵀGψ) exactly, which saves a mat-vec.
    `Gpsi` = G ψ from `g_times`. Masked slots have ψ = 0 and zero cross blocks, so
    their G and ω stay as they are.
    """
    R, n = spec.capacity, spec.n
    if spec.g_mode == "global":
        Gp = Gpsi.reshape(R * n)
        denom = 1.0 + dt * jnp.dot(psi.reshape(R * n), Gp)
        G_new = G - (dt / denom) * (Gp[:, None] * Gp[None, :])
        step = (dt * u_arc / denom) * Gpsi
    else:
        denom = 1.0 + dt * jnp.sum(psi * Gpsi, axis=-1)  # [R]
        scale = dt / denom
        G_new = G - scale[:, None, None] * (Gpsi[:, :, None] * Gpsi[:, None, :])
        step = (dt * u_arc / denom)[:, None] * Gpsi
    return G_new, omega - step


def forget_omega(active, lam, omega, params):
    """Step 5c: ω_i <- ω_i (1 - dt·omega_leak·(1 - λ_i)) in the active rules: a rule forgets
    what it learned while it does not fire, so an offset learned under a disturbance
    that has ended fades instead of striking when the rule fires again (0: off, and ω
    is left bit-identical). Masked slots are untouched."""
    c = params.dt * params.omega_leak * (1.0 - lam)
    return jnp.where(active[:, None], omega * (1.0 - c)[:, None], omega)


def leak_G(spec, G, params):
    """Step 5b (g_law="leak"): G <- G + c (g0·I - G), c = g_leak·dt in [0, 1].

    A convex mix of the SPD G and g0·I, so G stays SPD with eigenvalues in (0, g0]
    and exactly symmetric; a canonical (free) slot's block is g0·I already and its
    cross blocks zero, so it is left bit for bit. The gain no longer decays like 1/t:
    it settles where the excitation ψψᵀ balances the pull back to g0·I.
    """
    c = params.g_leak * params.dt
    if spec.g_mode == "global":
        target = params.g0 * jnp.eye(G.shape[0], dtype=G.dtype)
    else:
        target = params.g0 * jnp.eye(spec.n, dtype=G.dtype)[None]
    return G + c * (target - G)


def alpha_step(spec, alpha, u_arc, x_arc, params):
    """Step 6: α <- clip(α + dt·γ·(drive - leak), α_min, α_max).

    alpha_law="paper": drive = |u_ARC| (Kayacan's leaky law; every gain only rises
    while ν = 0). "gradient": drive_j = s·x_j, x = (e, ė, ∫e), s = u_ARC/α1 the
    sliding variable s_H (α1 >= α_min_1 > 0): the descent direction of ½ s² for a
    plant of positive input gain, so a gain falls when its term works against s
    (the adaptive-PID law on a sliding surface). alpha_leak="sigma": leak = ν·α;
    "emod": leak = ν·|u_ARC|·α (e-modification: no leak while the loop tracks).
    """
    if spec.alpha_law == "paper":
        drive = jnp.abs(u_arc)
    else:
        drive = (u_arc / alpha[0]) * x_arc
    leak = params.nu * alpha
    if spec.alpha_leak == "emod":
        leak = leak * jnp.abs(u_arc)
    a = alpha + params.dt * params.gamma * (drive - leak)
    return jnp.clip(a, params.alpha_min, params.alpha_max)


def error_trend(n, mean, m2, prev, u_arc):
    """Step 7: Welford over ε = |u_ARC|; rising iff μ_n + σ²_n exceeds the last value.

    Returns (n, mean, m2, level, rising) with level = μ_n + σ²_n, σ²_n = M2_n/n.
    """
    eps = jnp.abs(u_arc)
    n = n + 1.0
    delta = eps - mean
    mean = mean + delta / n
    m2 = m2 + delta * (eps - mean)
    level = mean + m2 / n
    return n, mean, m2, level, level - prev > 0
