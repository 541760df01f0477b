"""The static structure and base params of a study's runs (`Setup`): the plant and one
controller of a built kind, from the checked config, and the closed loop that flies them."""

from typing import Any, NamedTuple

from gcjax import Controller, loop
import plants_jax
from sweeps import build, controller_kinds


class Setup(NamedTuple):
    """The static structure and base params of a study's runs."""

    plant: object
    plant_params: object
    dt: float
    horizon_steps: int
    record_every: int
    n_sub: int
    kind: str  # the controller kind of the runs (controller_kinds.BUILT)
    controller: object
    ctrl_params: object  # stacked over channels [n_ch, ...]
    params_check: object  # fields of one channel -> params (the kind's own checks)
    channels: tuple


def build_setup(
    cfg: dict[str, Any],
    kind: str = "g",
    horizon: float | None = None,
    record_every: int | None = None,
) -> Setup:
    """Plant and one controller of a built kind (controller_kinds.BUILT) from the checked
    config."""
    exp = dict(cfg["experiment"])
    if record_every is not None:
        exp["record_every"] = record_every
    plant, pp, dt = build.build_plant(exp, cfg["plant"])
    steps = build.horizon_steps(exp, dt, horizon)
    ck = controller_kinds.built(kind, "controller")
    ctrl, cp = ck.build(cfg, plant, dt)
    return Setup(
        plant,
        pp,
        dt,
        steps,
        int(exp["record_every"]),
        int(exp["n_sub"]),
        kind,
        ctrl,
        cp,
        ck.params_check(cfg),
        tuple(plant.channels),
    )


def flight(
    plant: plants_jax.Plant,
    controller: Controller,
    *,
    horizon_steps: int,
    dt: float,
    **options: Any,
) -> loop.Simulator:
    """`loop.build_simulate` in the project's world (wind and RK4 of plants_jax.physics):
    the one place a study binds it; `options` are build_simulate's keywords."""
    return loop.build_simulate(
        plant, controller, physics=plants_jax.physics, horizon_steps=horizon_steps, dt=dt, **options
    )


def simulator(
    setup: Setup,
    controller: Controller | None = None,
    checkpoint: bool = False,
    record_every: int | None = None,
    steps: int | None = None,
    max_latency: int = 0,
) -> loop.Simulator:
    """The closed loop of `setup`'s runs (its controller, or `controller`)."""
    return flight(
        setup.plant,
        controller or setup.controller,
        horizon_steps=steps or setup.horizon_steps,
        dt=setup.dt,
        n_sub=setup.n_sub,
        record_every=record_every or setup.record_every,
        checkpoint=checkpoint,
        max_latency=max_latency,
    )


__all__ = ["Setup", "build_setup", "flight", "simulator"]
