"""Quasi-steady blade-element forces of flapping wings, integrated over the span in closed form.

Body frame x forward, y left, z up. A wing hinges at `root` (relative to the CG) on
side `side` (+1 left, -1 right) and sweeps in a stroke plane tilted forward about
body y by the stroke-plane angle beta: normal n = (sin b, 0, cos b), forward stroke
tangent t0 = (cos b, 0, -sin b). Its span points along
    s(phi) = side cos(phi) y + sin(phi) t0       (phi > 0: tip swept forward)
and an element at radius r moves with the flapping velocity r phidot e_t,
e_t = ds/dphi = cos(phi) t0 - side sin(phi) y. The chord (leading-edge direction)
sits at the pitch angle eta from the backward stroke tangent:
    c = -cos(eta) e_t + sin(eta) n,   eta = A_mn - A_p sin(theta + Psi)
so eta = 90 deg is a vertical wing and A_mn = 90 deg, A_p = 45 deg, Psi = 0 is
Wang's symmetric normal hovering (45 deg angle of attack at mid-stroke, both
half-strokes). Stroke angle phi = phi_a S(theta), theta = 2 pi f t, with the
Berman & Wang (2007) shape S = asin(kappa cos theta) / asin(kappa): kappa = 0 is the
pure cosine (the paper's F8 = 0), kappa -> 1 a triangle wave.

The element velocity relative to the air is linear in r: U(r) = a + r b with
a = v_body + omega x root - wind_body and b = omega x s + phidot e_t. After removing the
spanwise part, the span integral of chord * |U|^2 is exact in terms of the
non-dimensional moments of area (r1, r2):
    int c |U|^2 dr = S (|a|^2 + 2 R r1 a.b + R^2 r2^2 |b|^2),
and the angle of attack and the lift/drag directions are taken at the centre of
pressure of an r^2 loading, r* = R r3^3 / r2^2 (the reduction Purdue's Flappy uses).
"""

import jax
import jax.numpy as jnp

COEFFICIENTS = ("wang", "dickinson")


# 3-vectors are tuples (x, y, z) of equally ranked arrays (phase x wing), so that every
# operation below is elementwise and XLA fuses the whole wing model into a few kernels.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _axpy(k, a, b):
    """k a + b."""
    return (k * a[0] + b[0], k * a[1] + b[1], k * a[2] + b[2])


def stroke_shape(theta, kappa):
    """(S, dS/dtheta) of the Berman & Wang stroke waveform; kappa = 0 gives (cos, -sin)."""
    return _stroke_shape(jnp.cos(theta), jnp.sin(theta), kappa)


def _stroke_shape(c, s, kappa):
    small = kappa < 1e-4
    k_safe = jnp.where(small, 0.5, kappa)
    g = jnp.where(small, 1.0 - kappa**2 / 6.0, k_safe / jnp.arcsin(k_safe))  # kappa/asin(kappa)
    x = kappa * c
    x_small = jnp.abs(x) < 1e-4
    x_safe = jnp.where(x_small, 0.5, x)
    h = jnp.where(x_small, 1.0 + x**2 / 6.0, jnp.arcsin(x_safe) / x_safe)  # asin(x)/x
    return c * h * g, -s * g / jnp.sqrt(1.0 - x * x)


def _coefficients(c1, c2, model):
    """(C_L, C_D) from the chord's components along the velocity (c1) and the lift axis (c2).

    With alpha = atan2(c2, c1), sin 2a = 2 c1 c2 and cos 2a = c1^2 - c2^2: both pi-periodic,
    so the sign convention of the chord (leading vs trailing edge) does not matter.
    """
    s2 = 2.0 * c1 * c2
    c2a = c1 * c1 - c2 * c2
    if model == "wang":  # Wang, Birch & Dickinson 2004
        return 1.2 * s2, 1.4 - c2a
    # Dickinson, Lehmann & Sane 1999 fits on the unsigned angle of attack (degrees),
    # lift signed by sin 2 alpha.
    eps = 1e-12
    a_deg = jnp.degrees(jnp.arctan2(jnp.sqrt(c2 * c2 + eps), jnp.sqrt(c1 * c1 + eps)))
    cl = 0.225 + 1.58 * jnp.sin(jnp.radians(2.13 * a_deg - 7.20))
    cd = 1.92 - 1.55 * jnp.cos(jnp.radians(2.04 * a_deg - 9.82))
    sign = s2 / jnp.sqrt(s2 * s2 + 1e-8)
    return cl * sign, cd


def _computed_once(*xs):
    """The arrays unchanged, as x·I over the last axis (exact for finite x; scalars as they are).

    XLA's CPU fusion copies an elementwise producer into every consumer kernel, so each
    of the ~10 kernels after sin φ, cos φ, sin η, cos η evaluated them again (21 sines
    and cosines per wing element instead of 4). A dot's output cannot be duplicated:
    it is computed once and read.
    """
    return tuple(x @ jnp.eye(x.shape[-1], dtype=x.dtype) if x.ndim else x for x in xs)


def span_mean_square(a, b, R, r1_hat, r2_hat):
    """(1/S) int_0^R c(r) |a + r b|^2 dr, exact for any chord c(r) with these moments."""
    return _dot(a, a) + 2.0 * R * r1_hat * _dot(a, b) + (R * r2_hat) ** 2 * _dot(b, b)


def wing_force(theta, amplitude, phase, side, root, v_body, omega, wind_body, p, model):
    """Aerodynamic force (Fx, Fy, Fz), body frame, of wings at wingbeat phases theta (rad).

    theta, amplitude, phase, side and the root components broadcast against each other
    (same rank, e.g. (n_phase, 1) against (1, 4)); v_body, omega and wind_body are
    3-tuples of scalars (the rigid body's state).
    """
    sb, cb = jnp.sin(p.stroke_plane_angle), jnp.cos(p.stroke_plane_angle)
    st, ct = jnp.sin(theta), jnp.cos(theta)
    shape, dshape = _stroke_shape(ct, st, p.kappa)
    phi = amplitude * shape
    phidot = amplitude * (2.0 * jnp.pi * p.frequency) * dshape
    sp, cp = jnp.sin(phi), jnp.cos(phi)
    eta = p.mean_aoa - p.pitch_amplitude * (st * jnp.cos(phase) + ct * jnp.sin(phase))
    ce, se = jnp.cos(eta), jnp.sin(eta)
    sp, cp, ce, se = _computed_once(sp, cp, ce, se)
    s = (sp * cb, side * cp, -sp * sb)  # span
    e_t = (cp * cb, -side * sp, -cp * sb)  # forward stroke tangent ds/dphi
    chord = (-ce * e_t[0] + se * sb, -ce * e_t[1], -ce * e_t[2] + se * cb)

    w_root = _cross(omega, root)
    a = tuple(vb + wr - wb for vb, wr, wb in zip(v_body, w_root, wind_body))
    b = _axpy(phidot, e_t, _cross(omega, s))
    a = _axpy(-_dot(a, s), s, a)  # drop the spanwise parts
    b = _axpy(-_dot(b, s), s, b)
    R = p.wing_length
    q = span_mean_square(a, b, R, p.r1_hat, p.r2_hat)
    u_star = _axpy(R * p.r3_hat**3 / p.r2_hat**2, b, a)
    inv_speed = jax.lax.rsqrt(_dot(u_star, u_star) + 1e-18)
    e1 = tuple(u * inv_speed for u in u_star)  # wing velocity relative to the air
    e2 = _cross(s, e1)  # lift axis, normal to velocity and span
    cl, cd = _coefficients(_dot(chord, e1), _dot(chord, e2), model)
    k = 0.5 * p.rho * (p.wing_length * p.chord) * q
    return tuple(k * (cl * l - cd * d) for l, d in zip(e2, e1))
