"""The XLA CPU settings the project's programs run under (docs/performance.md).

XLA reads `XLA_FLAGS` once, when its first backend starts, so `apply` must run before
the first computation (importing JAX is fine). `python -m sweeps` applies them; a
library user calls `gcjax.xla_flags.apply()` at the top of a script. A flag the user's
`XLA_FLAGS` already sets is left as the user set it.

Why: XLA's CPU backend hands reductions to YNNPACK by default, which is slow on the
small trailing axes of the rule base (a [B, R, n] sum over R); keeping YNNPACK for dots
only doubles the controller update's throughput at capacity 8 (+30 % at 16), and leaves
the closed loops of both plants within the noise. Results move at rounding level.
"""

import os
from collections.abc import MutableMapping

#: flag -> value, appended to XLA_FLAGS where the flag is not already there
RECOMMENDED = {"--xla_cpu_experimental_ynn_fusion_type": "individual_dot,dot"}


def with_recommended(flags: str) -> str:
    """The XLA_FLAGS value `flags` plus every recommended flag it does not set."""
    extra = [f"{k}={v}" for k, v in RECOMMENDED.items() if k not in flags]
    return " ".join([flags.strip(), *extra]).strip()


def apply(environ: MutableMapping[str, str] | None = None) -> str:
    """Add the recommended flags to `environ["XLA_FLAGS"]` (default: the process's)."""
    env = os.environ if environ is None else environ
    env["XLA_FLAGS"] = with_recommended(env.get("XLA_FLAGS", ""))
    return env["XLA_FLAGS"]


__all__ = ["RECOMMENDED", "with_recommended", "apply"]
