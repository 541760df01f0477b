"""TOML configs checked against a schema of defaults: unknown keys and wrong types are errors.

A schema is a nested dict of default values. A table whose schema is `FREE` accepts
any keys (they are checked later by the component that receives them, e.g. a plant's
`make_params`). `--set dotted.key=value` overrides are parsed as TOML values.

Types follow the defaults: a boolean default takes booleans, an integer default
integers (1.5 is refused, not truncated), a float default finite numbers (nan and inf
refused), a string strings, a list lists whose items have the kind of the default's
items.
"""

import copy
import math
import os
import tomllib
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from gcjax.validate import InputError

FREE = "__free__"


class ConfigError(InputError):
    """A bad config: the message is one line naming the key."""


def check_choice(key: str, value: Any, allowed: Sequence[str]) -> str:
    """`value` must be one of `allowed` (one-line ConfigError naming `key`)."""
    if value not in allowed:
        raise ConfigError(f"config key {key} = {value!r}: must be one of {', '.join(allowed)}")
    return value


def _kind(default):
    """The kind of a default value: bool, int, float, str, list, other."""
    for kind in (bool, int, float, str, list):
        if isinstance(default, kind):
            return kind
    return object


def _check_value(path, default, value):
    kind = _kind(default)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {path} = {value!r}: must be a boolean")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {path} = {value!r}: must be an integer")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {path} = {value!r}: must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"config key {path} = {value!r}: must be a finite number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {path} = {value!r}: must be a string")
        return value
    if kind is list:
        if not isinstance(value, list):
            raise ConfigError(f"config key {path} = {value!r}: must be a list")
        kinds = {_kind(d) for d in default}
        if len(kinds) == 1:
            item = default[0]
            if kinds == {int}:  # a list of integer defaults: numbers are meant
                item = 0.0
            return [_check_value(f"{path}[{i}]", item, v) for i, v in enumerate(value)]
        return value
    return value


def _defaults(schema):
    """The schema's default values, free tables empty."""
    if schema == FREE:
        return {}
    if isinstance(schema, dict):
        return {k: _defaults(v) for k, v in schema.items()}
    return copy.deepcopy(schema)


def merge(schema: dict[str, Any] | str, user: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return schema defaults updated by `user`, rejecting unknown keys and wrong types."""
    if schema == FREE:
        if not isinstance(user, dict):
            raise ConfigError(f"config key {prefix} = {user!r}: must be a table")
        return copy.deepcopy(user)
    out = _defaults(schema)
    for key, value in user.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in schema:
            allowed = ", ".join(sorted(schema)) or "none"
            raise ConfigError(f"config key {path}: unknown (allowed here: {allowed})")
        default = schema[key]
        if isinstance(default, dict) or default == FREE:
            if not isinstance(value, dict):
                raise ConfigError(f"config key {path} = {value!r}: must be a table")
            out[key] = merge(default, value, path)
        else:
            out[key] = _check_value(path, default, value)
    return out


def parse_set(item: str) -> tuple[list[str], Any]:
    """'a.b.c=value' -> (['a','b','c'], value); the value is read as TOML (bare words as
    strings)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: must look like dotted.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p.strip() for p in key.split(".")):
        raise ConfigError(f"--set {item!r}: must look like dotted.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    if isinstance(value, dict):
        raise ConfigError(
            f"--set {key}: a whole table is not replaced by --set; set its "
            f"keys one by one ({key}.KEY=VALUE)"
        )
    return [p.strip() for p in key.split(".")], value


def packaged(name: str) -> Path:
    """Path of a config shipped with the package: configs/NAME (the package `sweeps.configs`)."""
    return Path(str(resources.files("sweeps.configs").joinpath(name)))


def load(
    schema: dict[str, Any] | str,
    path: Path | str | None = None,
    sets: Iterable[str] = (),
    text: str | None = None,
) -> dict[str, Any]:
    """Defaults <- TOML file (or `text`) <- `--set` overrides, all checked against `schema`."""
    user = {}
    if path is not None:
        user = read_toml(path)
    elif text is not None:
        user = tomllib.loads(text)
    return merge(schema, apply_sets(user, sets))


def read_toml(path: Path | str) -> dict[str, Any]:
    """The tables of a TOML file; a missing, unreadable or invalid file is one line.

    A bare file name that is not in the working folder names a packaged config
    (`--config paper_hexacopter_scratch.toml` works where the package is installed)."""
    if (
        not os.path.exists(path)
        and os.path.basename(path) == str(path)
        and packaged(str(path)).is_file()
    ):
        path = packaged(str(path))
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: not found") from None
    except IsADirectoryError:
        raise ConfigError(f"--config {path}: is a folder, not a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"--config {path}: cannot be read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"--config {path}: not valid TOML ({msg})") from None


def _table_at(user, keys):
    node = user
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            return False
        node = node[k]
    return isinstance(node, dict)


def apply_sets(user: dict[str, Any], sets: Iterable[str]) -> dict[str, Any]:
    """The user's tables with each `dotted.key=value` of `sets` written in (unchecked);
    a `--set` that would replace a whole table is refused."""
    for item in sets:
        keys, value = parse_set(item)
        if _table_at(user, keys):
            key = ".".join(keys)
            raise ConfigError(
                f"--set {key}: {key} is a table; a whole table is not replaced "
                f"by --set; set its keys one by one ({key}.KEY=VALUE)"
            )
        patch = value
        for k in reversed(keys):
            patch = {k: patch}
        user = _deep_update(user, patch)
    return user


def _deep_update(base, patch):
    out = copy.deepcopy(base)
    for k, v in patch.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = v
    return out


def get_path(cfg: dict[str, Any], dotted: str) -> Any:
    """Value at 'a.b.c' in a nested dict."""
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"config key {dotted}: not found")
        node = node[part]
    return node
