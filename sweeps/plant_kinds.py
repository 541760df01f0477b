"""The plant kinds the experiments know, as data: one entry per plant.

An entry says how to build the plant from the experiment table and what the commands
need to know of it beyond the `Plant` interface. Nothing outside this module chooses by
a plant's name (tests/test_kinds.py greps for that); a command takes `--plant X` where
its packaged config `COMMAND_X.toml` exists (`with_config`).
"""

from types import MappingProxyType
from typing import Any, Callable, Mapping, NamedTuple

from gcjax import references
from gcjax.references import RefParams
from plants_jax import Plant, altitude_references, events, fwmav, hexacopter, small
from sweeps.config import check_choice, packaged


class PlantKind(NamedTuple):
    name: str
    factory: Callable[..., Plant]  # keyword options -> Plant (every option has a default)
    #: experiment-table keys passed to the factory -> their allowed values
    options: Mapping = MappingProxyType({})
    #: channel -> the channel whose reference it follows (and is plotted with, not alone)
    reference_alias: Mapping = MappingProxyType({})
    #: the paper's own table for this plant (packaged `sweeps/data` CSV; "" = none)
    paper_table: str = ""
    #: the plant's own reference presets (id -> `make_reference` fields), beside its module
    references: Mapping = MappingProxyType({})


REGISTRY = MappingProxyType(
    {
        k.name: k
        for k in (
            PlantKind(
                "fwmav",
                fwmav.fwmav,
                paper_table="bifw_table.csv",
                options=MappingProxyType(
                    {"fidelity": ("resolved", "averaged"), "attitude": ("hold", "free")}
                ),
                references=MappingProxyType(altitude_references.REFERENCES),
            ),
            PlantKind(
                "hexacopter",
                hexacopter.hexacopter,
                reference_alias=MappingProxyType({"cg_x": "pitch", "cg_y": "roll"}),
                references=MappingProxyType(hexacopter.REFERENCES),
            ),
            PlantKind(
                "vertical_mass",
                small.vertical_mass,
                references=MappingProxyType(altitude_references.REFERENCES),
            ),
        )
    }
)


def _merged(kinds):
    """Every plant's presets in one table: an id two plants share must mean the same
    reference (the altitude set of the flapping MAV and the vertical mass)."""
    table = {}
    for kind in kinds:
        for rid, fields in kind.references.items():
            if table.setdefault(rid, fields) != fields:
                raise ValueError(f"reference id {rid!r}: two plants give it different fields")
    return MappingProxyType(table)


#: every plant's reference presets (an id means one reference across plants; tested)
REFERENCES = _merged(REGISTRY.values())


def reference(name: str, **overrides: Any) -> RefParams:
    """`references.make_reference` over every plant's presets (or a bare kind name)."""
    return references.make_reference(name, presets=REFERENCES, **overrides)


def build(exp: Mapping[str, Any]) -> Plant:
    """The plant the experiment table names, with the options its kind reads from it."""
    kind = get(exp["plant"])
    return kind.factory(
        **{
            k: check_choice(f"experiment.{k}", exp[k], allowed)
            for k, allowed in kind.options.items()
        }
    )


def get(name: str, key: str = "experiment.plant") -> PlantKind:
    """The registry entry of plant `name` (one-line ConfigError naming `key` if unknown)."""
    return REGISTRY[check_choice(key, name, tuple(REGISTRY))]


def of(plant: Plant) -> PlantKind:
    """The registry entry of a built plant (an unregistered one, e.g. a test's, gets the
    defaults: no alias, no paper table)."""
    return REGISTRY.get(plant.name) or PlantKind(plant.name, lambda: plant)


def with_config(command: str) -> list[str]:
    """The plants that have a packaged config `COMMAND_PLANT.toml` (the `--plant` choices)."""
    return [n for n in REGISTRY if packaged(f"{command}_{n}.toml").is_file()]


def with_events() -> list[str]:
    """The plants with payload and actuator-fault models (`plants_jax.events.supports`)."""
    return [n for n, k in REGISTRY.items() if events.supports(k.factory())]


def plotted_channels(plant: Plant) -> list[int]:
    """Indices of the channels plotted on their own (not following another's reference)."""
    alias = of(plant).reference_alias
    return [c for c, ch in enumerate(plant.channels) if ch not in alias]


__all__ = [
    "PlantKind",
    "REGISTRY",
    "build",
    "get",
    "of",
    "with_config",
    "with_events",
    "plotted_channels",
]
