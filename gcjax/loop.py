"""The closed loop: plant + per-channel controllers + reference + wind as one `lax.scan`.

`build_simulate` fixes the static structure once (plant, controller kind, horizon,
recording stride, checkpointing) and returns a pure
`simulate(plant_params, ctrl_params, scenario) -> Trace` that runs unchanged under
`vmap` (over any argument) and `jax.grad`.

The loop's carry is exposed so a run can be split in time (long horizons: progress
and resume per segment): `simulate.start` makes the carry,
`simulate.advance` runs a number of recorded blocks, `simulate.finish` turns the
final carry and the concatenated records into the `Trace`. `simulate` itself is
start + advance(all blocks) + finish, so both paths run the same code.

Controller params and state carry a leading channel axis `[n_ch]`: one controller
per plant channel, all of one kind, run as one vmapped state (the hexacopter's
five loops; the flapping MAV's single altitude loop has `n_ch = 1`).

`Scenario.events` (optional, `ScenarioEvents`) adds what a robustness study varies per
run (docs/scenarios.md): plant randomisation, a payload change and an actuator fault
(the physics' `events`), latency, noise, dropouts and a rate limit (`gcjax.sensing`).
Without it the loop is the one it always was; with neutral values it is bit-identical.

The world around the plant is passed in (`physics`, a `Physics`: the disturbance model,
the integrator, the event model), so this package needs nothing of `plants_jax`;
`plants_jax.physics` is that package's world (its wind, RK4, its events).
"""

import dataclasses
from collections.abc import Sequence
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gcjax import sensing
from gcjax._loop_world import LoopWorld, event_plant, scenario_parts
from gcjax._types import Controller
from gcjax.validate import fail, integer


class Physics(NamedTuple):
    """What the loop needs of the world besides the plant and the controller.

    disturbance: `init(key, params) -> state`, `step(state, t, dt, params) -> (state,
      v_air (3,) world frame)`; its params are the scenario's `wind`.
    integrator: `(plant, state, actuator, v_air, params, dt, n_sub) -> state`, one
      control step of the plant with actuator and air velocity held.
    events: `randomised(params, plant_events)` and `at(t, plant_events)` (the inputs of
      `Plant.dynamics_ev`), or None for a world without plant events.

    Any object with these three attributes serves (`plants_jax.physics` is a module).
    """

    disturbance: Any
    integrator: Callable
    events: Any = None


class Scenario(NamedTuple):
    """What a run faces: references per channel, wind, the PRNG key, sensor noise σ per channel."""

    ref: Any  # RefParams with leading [n_ch]
    wind: Any  # WindParams
    key: jax.Array  # PRNG key (sensor noise and turbulence)
    noise_std: jax.Array  # [n_ch], standard deviation of additive noise on y
    events: Any = None  # ScenarioEvents or None (nothing beyond the above)


class ScenarioEvents(NamedTuple):
    """Per-run scenario params (docs/scenarios.md); either part may be None (static)."""

    plant: Any = None  # plants_jax.events.PlantEvents
    sensing: Any = None  # gcjax.sensing.SensingParams


class Trace(NamedTuple):
    """Recorded samples (every `record_every`-th step) and exact whole-run accumulators."""

    t: jax.Array  # [n_rec]
    r: jax.Array  # [n_rec, n_ch]
    y: jax.Array  # [n_rec, n_ch] true (noise-free) output
    e: jax.Array  # [n_rec, n_ch] error the controller saw (measured output)
    edot: jax.Array  # [n_rec, n_ch]
    u: jax.Array  # [n_rec, n_ch] controller output
    n_rules: jax.Array  # [n_rec, n_ch]
    saturated: jax.Array  # [n_rec, n_ch]
    sum_e2: jax.Array  # [n_ch] Σ e² over every step (exact RMSE at any stride)
    n_steps: jax.Array  # number of steps accumulated
    max_abs_u: jax.Array  # [n_ch]
    diverged: jax.Array  # bool: plant state went non-finite or past `diverge_bound`
    ctrl_state: Any  # final controller state (counters live here)
    plant_state: Any  # final plant state
    sum_u2: Any = None  # [n_ch] Σ u² over every step (control effort at any stride)
    sense: Any = None  # final gcjax.sensing.SenseState (its counters), with sensing events


class Records(NamedTuple):
    """One recorded sample per block, stacked along time (the per-sample fields of `Trace`)."""

    t: jax.Array
    r: jax.Array
    y: jax.Array
    e: jax.Array
    edot: jax.Array
    u: jax.Array
    n_rules: jax.Array
    saturated: jax.Array


class Carry(NamedTuple):
    """The state of a run between steps: plant, controllers, wind, PRNG key, accumulators,
    step count `k`. Every leaf is an array (save it to resume a run later)."""

    plant: Any
    ctrl: Any
    wind: Any
    key: jax.Array
    saturated: jax.Array
    sum_e2: jax.Array
    max_abs_u: jax.Array
    diverged: jax.Array
    k: jax.Array
    sum_u2: jax.Array
    sense: Any = None  # gcjax.sensing.SenseState when the scenario has sensing events


def default_reference() -> Callable[..., tuple[jax.Array, jax.Array, jax.Array]]:
    from gcjax.references import reference_derivs

    return reference_derivs


@dataclasses.dataclass(frozen=True)
class Simulator:
    """A built closed loop: call it, `simulate(plant_params, ctrl_params, scenario) ->
    Trace`, or run it split in time through its carry (`start`, `advance`, `finish`; a
    call is exactly these three), with the static structure it was built with. A frozen
    dataclass, not a NamedTuple: `jax.jit` keeps weak references to what it compiles."""

    start: Callable  # (pp, cp, scenario) -> Carry
    advance: Callable  # (carry, pp, cp, scenario, n_blocks) -> (Carry, Records)
    finish: Callable  # (carry, records) -> Trace
    horizon_steps: int
    dt: float
    n_channels: int
    record_every: int
    n_blocks: int  # horizon_steps // record_every
    max_latency: int

    def __call__(self, plant_params: Any, ctrl_params: Any, scenario: Scenario) -> "Trace":
        c0 = self.start(plant_params, ctrl_params, scenario)
        cT, rec = self.advance(c0, plant_params, ctrl_params, scenario, self.n_blocks)
        return self.finish(cT, rec)


def _checked_sizes(horizon_steps, record_every, n_sub, max_latency, dt):
    """(horizon_steps, record_every, n_sub, max_latency) as ints, each checked, and dt > 0."""
    horizon_steps = integer("horizon_steps", horizon_steps, lo=1)
    record_every = integer("record_every", record_every, lo=1)
    n_sub = integer("n_sub", n_sub, lo=1)
    max_latency = integer("max_latency", max_latency, lo=0)
    if not dt > 0:
        fail("dt", dt, "> 0")
    if horizon_steps % record_every:
        fail("record_every", record_every, f"a divisor of horizon_steps = {horizon_steps}")
    return horizon_steps, record_every, n_sub, max_latency


def build_simulate(
    plant: Any,
    controller: Controller,
    *,
    physics: Physics,
    horizon_steps: int,
    dt: float,
    n_sub: int = 1,
    record_every: int = 1,
    checkpoint: bool = False,
    reference_fn: Callable | None = None,
    diverge_bound: float = 1e6,
    max_latency: int = 0,
) -> Simulator:
    """Build the closed loop, a `Simulator`: `simulate(plant_params, ctrl_params, scenario)
    -> Trace` (static structure fixed here).

    plant: a plants_jax.Plant; controller: a `Controller`, one per channel (vmapped over
      the leading [n_ch] of its params and state).
    physics: the disturbance model, integrator and event model (`Physics`;
      `plants_jax.physics` for this project's plants).
    horizon_steps: number of control steps; must be a multiple of `record_every`.
    dt: control (and plant) step, s; `n_sub` RK4 sub-steps per control step.
    record_every: stride of the recorded samples; accumulators see every step.
    checkpoint: rematerialise each recorded block under reverse mode
      (`jax.checkpoint` on the inner scan) so gradient memory grows with the number
      of blocks, not of steps; choose `record_every ≈ sqrt(horizon_steps)`.
    max_latency: length of the sensing latency buffer (static; a scenario's latency is
      clipped to it). Only used by scenarios with sensing events.

    The `Simulator` also holds `start(pp, cp, scenario) -> Carry`,
    `advance(carry, pp, cp, scenario, n_blocks) -> (Carry, Records)` and
    `finish(carry, records) -> Trace` (records of several advances concatenated along
    their time axis), and `n_blocks = horizon_steps // record_every`.
    """
    horizon_steps, record_every, n_sub, max_latency = _checked_sizes(
        horizon_steps, record_every, n_sub, max_latency, dt
    )
    lp = _Loop(
        plant,
        event_plant(plant),
        controller,
        physics,
        reference_fn or default_reference(),
        dt,
        n_sub,
        record_every,
        checkpoint,
        diverge_bound,
        max_latency,
        len(plant.channels),
    )
    return lp.simulator(horizon_steps)


@dataclasses.dataclass(frozen=True, eq=False)
class _Loop(LoopWorld):
    """The static structure of one built loop with its controller step and scans; its
    `start`, `advance` and `finish` are the `Simulator`'s."""

    def simulator(self, horizon_steps: int) -> Simulator:
        """The `Simulator` of this loop over `horizon_steps` control steps."""
        return Simulator(
            self.start,
            self.advance,
            self.finish,
            horizon_steps,
            self.dt,
            self.n_ch,
            self.record_every,
            horizon_steps // self.record_every,
            self.max_latency,
        )

    def _one_step(self, c: Carry, pp, cp, sc: Scenario):
        t = c.k.astype(c.sum_e2.dtype) * self.dt
        pev, sev = scenario_parts(sc)
        sense, key, obs, y = self._observe(c, pp, sc, t, sev)
        ctrl, u, info = jax.vmap(self.controller.update)(c.ctrl, obs, cp)
        u_act = u
        if sev is not None:
            sense, u_act, limited = sensing.rate_limit(sense, sev, c.k, t, u, self.dt)
        act, sat = self.plant.actuator(u_act, pp)
        if sev is not None:
            sat = sat | limited
        wstate, new_plant, diverged = self._integrate(c, pp, sc, t, act, pev)
        e = obs.r - y
        carry = Carry(
            new_plant,
            ctrl,
            wstate,
            key,
            sat,
            c.sum_e2 + jnp.where(diverged, 0.0, e * e),
            jnp.maximum(c.max_abs_u, jnp.abs(u)),
            diverged,
            c.k + 1,
            c.sum_u2 + jnp.where(diverged, 0.0, u * u),
            sense,
        )
        rec = (t, obs.r, y, obs.e, obs.edot, u, info["n_rules"], c.saturated)
        return carry, rec

    def _block(self, c, pp, cp, sc):
        if self.record_every == 1:
            return self._one_step(c, pp, cp, sc)

        # One scan over the block keeps the step's record at i = 0, so `_one_step` is
        # traced (and compiled) once, not once more for a peeled first step.
        def body(carry, i):
            cc, first = carry
            cc, rec = self._one_step(cc, pp, cp, sc)
            return (
                cc,
                jax.tree_util.tree_map(lambda f, x: jnp.where(i == 0, x, f), first, rec),
            ), None

        shapes = jax.eval_shape(lambda: self._one_step(c, pp, cp, sc)[1])
        first = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
        (c1, first), _ = jax.lax.scan(body, (c, first), jnp.arange(self.record_every))
        return c1, first

    def start(self, plant_params, ctrl_params, scenario: Scenario) -> Carry:
        """The carry at t = 0 (step k = 0)."""
        check_dt(ctrl_params, self.dt)
        sev = scenario_parts(scenario)[1]
        pp0 = self._run_params(plant_params, scenario)
        pstate = self.plant.init_state(pp0)
        dtype = jnp.asarray(jax.tree_util.tree_leaves(pstate)[0]).dtype
        cstate = jax.vmap(self.controller.init)(ctrl_params)
        key, k_wind = jax.random.split(scenario.key)
        wstate = self.physics.disturbance.init(k_wind, scenario.wind)
        zeros = jnp.zeros((self.n_ch,), dtype)
        sense = None
        if sev is not None:
            y0, ydot0 = self.plant.outputs(pstate, pp0)
            sense = sensing.init(y0, ydot0, self.max_latency)
        return Carry(
            pstate,
            cstate,
            wstate,
            key,
            jnp.zeros((self.n_ch,), bool),
            zeros,
            zeros,
            jnp.asarray(False),
            jnp.asarray(0, jnp.int32),
            zeros,
            sense,
        )

    def advance(
        self, carry: Carry, plant_params, ctrl_params, scenario: Scenario, n_blocks: int
    ) -> tuple[Carry, Records]:
        """Run `n_blocks` (static) recorded blocks of `record_every` steps from `carry`."""
        n_blocks = integer("n_blocks", n_blocks, lo=1)
        plant_params = self._run_params(plant_params, scenario)
        block = jax.checkpoint(self._block) if self.checkpoint else self._block
        carry, rec = jax.lax.scan(
            lambda c, _: block(c, plant_params, ctrl_params, scenario), carry, None, length=n_blocks
        )
        return carry, Records(*rec)

    def finish(self, carry: Carry, records: Records) -> Trace:
        """The Trace of a run from its final carry and all its records (time-concatenated)."""
        return Trace(
            *records,
            carry.sum_e2,
            carry.k,
            carry.max_abs_u,
            carry.diverged,
            carry.ctrl,
            carry.plant,
            carry.sum_u2,
            carry.sense,
        )


def check_dt(ctrl_params: Any, dt: float) -> None:
    """One line where the controller params step at another dt than the loop (a params
    `dt` field, any channel). Concrete params only: under jit or vmap the params are traced
    and whoever built them answers for their dt (the sweeps give every controller the
    experiment's)."""
    got = getattr(ctrl_params, "dt", None)
    if got is None:
        return
    try:
        got = np.asarray(got, dtype=float)
    except jax.errors.TracerArrayConversionError:
        return
    bad = ~np.isclose(got, dt, rtol=1e-6, atol=0.0)
    if np.any(bad):
        fail(
            "ctrl_params.dt",
            float(f"{got[bad].ravel()[0] if got.ndim else got:.7g}"),
            f"the loop's dt = {dt:g} s (make the controller's params with dt={dt:g})",
        )


def stack(trees: Sequence[Any]) -> Any:
    """Stack a list of pytrees (e.g. per-channel params) along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def rmse(trace: Trace) -> jax.Array:
    """Exact whole-run RMSE per channel from the accumulators (any leading batch axes);
    NaN for a diverged run (its error stopped accumulating when the plant froze)."""
    value = jnp.sqrt(trace.sum_e2 / jnp.expand_dims(trace.n_steps, -1))
    return jnp.where(jnp.expand_dims(trace.diverged, -1), jnp.nan, value)
