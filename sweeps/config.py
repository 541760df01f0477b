"""TOML configs checked against a schema of defaults: unknown keys and wrong types are errors.

A schema is a nested dict of default values. A table whose schema is `FREE` accepts
any keys (they are checked later by the component that receives them, e.g. a plant's
`make_params`). `--set dotted.key=value` overrides are parsed as TOML values.
"""
import copy
import tomllib
from importlib import resources
from pathlib import Path

from plants_jax.validate import InputError

FREE = "__free__"


class ConfigError(InputError):
    """A bad config: the message is one line naming the key."""


def _check_value(path, default, value):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"config key {path} = {value!r}: must be a boolean")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {path} = {value!r}: must be a number")
        return float(value) if isinstance(default, float) else value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"config key {path} = {value!r}: must be a string")
        return value
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(f"config key {path} = {value!r}: must be a list")
        return value
    return value


def _defaults(schema):
    """The schema's default values, free tables empty."""
    if schema == FREE:
        return {}
    if isinstance(schema, dict):
        return {k: _defaults(v) for k, v in schema.items()}
    return copy.deepcopy(schema)


def merge(schema, user, prefix=""):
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


def parse_set(item):
    """'a.b.c=value' -> (['a','b','c'], value); the value is read as TOML (bare words as strings)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: must look like dotted.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {item!r}: must look like dotted.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def packaged(name):
    """Path of a config shipped with the package: configs/NAME (the package `sweeps.configs`)."""
    return Path(str(resources.files("sweeps.configs").joinpath(name)))


def load(schema, path=None, sets=(), text=None):
    """Defaults <- TOML file (or `text`) <- `--set` overrides, all checked against `schema`."""
    user = {}
    if path is not None:
        try:
            with open(path, "rb") as f:
                user = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file {path}: not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: not valid TOML ({exc})") from None
    elif text is not None:
        user = tomllib.loads(text)
    return merge(schema, apply_sets(user, sets))


def apply_sets(user, sets):
    """The user's tables with each `dotted.key=value` of `sets` written in (unchecked)."""
    for item in sets:
        keys, value = parse_set(item)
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


def get_path(cfg, dotted):
    """Value at 'a.b.c' in a nested dict."""
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"config key {dotted}: not found")
        node = node[part]
    return node
