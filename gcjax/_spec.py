"""GSpec: the static structure of a G-controller (capacity, features, modes).

Everything here is fixed at build time: changing it may recompile, changing a
float hyperparameter (in `GParams`) must not.
"""

from dataclasses import dataclass

from gcjax.validate import choice, fail, integer

#: Features a rule can see, in the order `update` builds them from an `Obs`.
FEATURES = ("e", "edot", "int_e", "y", "r")
#: Signals a consequent can be linear in (`consequent_inputs`): the features plus the
#: reference's derivatives, which let the rules learn a feedforward.
CONSEQUENT_INPUTS = FEATURES + ("rdot", "rddot")
G_MODES = ("global", "local")
WIDTH_INITS = ("kfs", "distance")
#: How G evolves: "paper" (Ġ = -GψψᵀG, the gain falls like 1/t) or "leak" (the same,
#: plus g_leak·(g0·I - G): bounded in (0, g0·I], never asleep).
G_LAWS = ("paper", "leak")
#: How α evolves: "paper" (Kayacan's |u_ARC| ramp, only rises while ν = 0) or
#: "gradient" (sign-carrying: α̇_j = γ_j (s x_j - ν_j α_j), s the sliding variable).
ALPHA_LAWS = ("paper", "gradient")
#: The leak of the α law: "sigma" (-ν·α, Kayacan's leaky law, the spec's reading of the
#: print: it pulls α to α_min whenever the drive is small) or "emod" (-ν·|u_ARC|·α,
#: Narendra and Annaswamy's e-modification: it vanishes with the error, so a loop that
#: tracks keeps the gains it learned).
ALPHA_LEAKS = ("sigma", "emod")
#: The learning parts `learn` can switch on: consequents (ω and G, step 5), the sliding
#: gains (α, step 6) and the structure (rules after the first one, steps 8-10).
LEARN_PARTS = ("consequents", "alpha", "structure")


@dataclass(frozen=True)
class GSpec:
    """Static structure of the G-controller; frozen and hashable (a jit static arg).

    capacity: rule slots R (>= 1); rules live in masked slots, never allocated.
    features: names from FEATURES, distinct, in the order they enter z.
    g_mode: "global" (one [R·n, R·n] G, the paper) or "local" ([R, n, n] blocks).
    prune, merge: enable rule pruning (ERS) and merging.
    width_init: width of a grown rule, "kfs" (Σ⁻¹ = k_fs·I) or "distance"
      (ε-completeness from the distance to the winner).
    consequent_inputs: what the consequents are linear in, x_e = [1, x]: None (the
      premise features z, the paper) or names from CONSEQUENT_INPUTS, each scaled by
      GParams.x_scale and clipped to [-1, 1].
    g_law, alpha_law, alpha_leak: the learning laws of G and α and the α law's leak
      (G_LAWS, ALPHA_LAWS, ALPHA_LEAKS); "paper" and "sigma" are the spec's reading.
    learn: the parts that learn (LEARN_PARTS); a part left out keeps its state bit for
      bit: ω and G, or α, or every rule field once the first rule exists (no growth,
      no premise adaptation, no prune or merge). () is the fixed law u = u_ARC(α_init).
    """

    capacity: int
    features: tuple = ("e", "edot")
    g_mode: str = "global"
    prune: bool = False
    merge: bool = False
    width_init: str = "kfs"
    consequent_inputs: tuple | None = None
    g_law: str = "paper"
    alpha_law: str = "paper"
    alpha_leak: str = "sigma"
    learn: tuple = LEARN_PARTS

    def __post_init__(self):
        integer("capacity", self.capacity, lo=1)
        feats = self.features
        if isinstance(feats, str) or not isinstance(feats, (tuple, list)):
            fail("features", feats, f"a tuple of names from {FEATURES}")
        feats = tuple(feats)
        if not feats:
            fail("features", feats, f"a non-empty tuple of names from {FEATURES}")
        for f in feats:
            if f not in FEATURES:
                fail("features", feats, f"a tuple of names from {FEATURES} (got {f!r})")
        if len(set(feats)) != len(feats):
            fail("features", feats, "a tuple of distinct names")
        object.__setattr__(self, "features", feats)
        object.__setattr__(self, "capacity", int(self.capacity))
        choice("g_mode", self.g_mode, G_MODES)
        choice("width_init", self.width_init, WIDTH_INITS)
        choice("g_law", self.g_law, G_LAWS)
        choice("alpha_law", self.alpha_law, ALPHA_LAWS)
        choice("alpha_leak", self.alpha_leak, ALPHA_LEAKS)
        ci = self.consequent_inputs
        if ci is not None:
            if isinstance(ci, str) or not isinstance(ci, (tuple, list)):
                fail("consequent_inputs", ci, f"None or a tuple of names from {CONSEQUENT_INPUTS}")
            ci = tuple(ci)
            bad = [c for c in ci if c not in CONSEQUENT_INPUTS]
            if bad or len(set(ci)) != len(ci):
                fail(
                    "consequent_inputs",
                    ci,
                    f"None or a tuple of distinct names from {CONSEQUENT_INPUTS}",
                )
            object.__setattr__(self, "consequent_inputs", ci)
        ln = self.learn
        if (
            isinstance(ln, str)
            or not isinstance(ln, (tuple, list))
            or any(p not in LEARN_PARTS for p in ln)
            or len(set(ln)) != len(tuple(ln))
        ):
            fail("learn", ln, f"a tuple of distinct names from {LEARN_PARTS}")
        object.__setattr__(self, "learn", tuple(p for p in LEARN_PARTS if p in ln))
        for name in ("prune", "merge"):
            if not isinstance(getattr(self, name), bool):
                fail(name, getattr(self, name), "True or False")

    @property
    def n_features(self) -> int:
        """k, the length of the rule input z."""
        return len(self.features)

    k = n_features

    @property
    def n(self) -> int:
        """n consequent parameters per rule: the bias and one per consequent input."""
        return len(self.consequent_index) + 1

    @property
    def consequent_index(self) -> tuple[int, ...]:
        """Positions of the consequent inputs in CONSEQUENT_INPUTS."""
        names = self.features if self.consequent_inputs is None else self.consequent_inputs
        return tuple(CONSEQUENT_INPUTS.index(c) for c in names)

    @property
    def feature_index(self) -> tuple[int, ...]:
        """Positions of the features in (e, edot, int_e, y, r)."""
        return tuple(FEATURES.index(f) for f in self.features)
