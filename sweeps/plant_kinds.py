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
from plants_jax import Plant, events, fwmav, hexacopter, small
from sweeps.config import check_choice, packaged


class PlantKind(NamedTuple):
    name: str
    factory: Callable[..., Plant]      # keyword options -> Plant (every option has a default)
    #: experiment-table keys passed to the factory -> their allowed values
    options: Mapping = MappingProxyType({})
    #: channel -> the channel whose reference it follows (and is plotted with, not alone)
    reference_alias: Mapping = MappingProxyType({})
    #: the paper's own table for this plant (packaged `sweeps/data` CSV; "" = none)
    paper_table: str = ""
    #: the plant's own reference presets (id -> `make_reference` fields), beside its module
    references: Mapping = MappingProxyType({})


REGISTRY = MappingProxyType({k.name: k for k in (
    PlantKind("fwmav", fwmav.fwmav, paper_table="bifw_table.csv",
              options=MappingProxyType({"fidelity": ("resolved", "averaged"),
                                        "attitude": ("hold", "free")})),
    PlantKind("hexacopter", hexacopter.hexacopter,
              reference_alias=MappingProxyType({"cg_x": "pitch", "cg_y": "roll"}),
              references=MappingProxyType(hexacopter.REFERENCES)),
    PlantKind("vertical_mass", small.vertical_mass),
)})


#: every plant's reference presets (ids are unique across plants; tested)
REFERENCES = MappingProxyType({rid: fields for kind in REGISTRY.values()
                               for rid, fields in kind.references.items()})


def reference(name: str, **overrides: Any) -> RefParams:
    """`references.make_reference` over the generic presets and every plant's own."""
    return references.make_reference(name, presets=REFERENCES, **overrides)


def build(exp: Mapping[str, Any]) -> Plant:
    """The plant the experiment table names, with the options its kind reads from it."""
    kind = get(exp["plant"])
    return kind.factory(**{k: check_choice(f"experiment.{k}", exp[k], allowed)
                           for k, allowed in kind.options.items()})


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


__all__ = ["PlantKind", "REGISTRY", "build", "get", "of", "with_config", "with_events",
           "plotted_channels"]
