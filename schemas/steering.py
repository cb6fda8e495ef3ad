"""Steering strategies' parameters: one pydantic model per strategy, a union discriminated on `name`.

Synthesis and evaluation select strategies by these models (the behaviour is in `actvla.steering`,
one registered class per name); presets and `--set strategy.KEY=VALUE` fill them. Each model
also spells its identity: the steering key of `synthetic_episodes`/`lambda_probes` rows and of
attempt uids (`key`), and the `evaluations` steering column (`describe`). Those strings are the
ones the mode flags wrote before strategies had names, so a workspace synthesised then resumes;
`parse_key` reads any of them back.
"""
from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, Sequence, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

RELABEL_LIFT_M = 0.05  # relabel hands over to B at this lift (notebook/results.md §27), in synthesis and evaluation
GraspMapping = Literal["off", "a", "ab"]


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    schedule: ClassVar[bool] = False  # whether λ (policy queries) times the strategy: searched when unset
    uses_latents: ClassVar[bool] = False  # whether it reads the base tasks' mean text latents

    def key(self, driver: str) -> str:
        """The steering key of its synthetic attempts (part of their uid; the manifest's `steering`)."""
        raise NotImplementedError

    def describe(self, latents_file: str = "") -> str:
        """The `evaluations` steering column of an evaluation steered by it (λ = each task's own if unset)."""
        raise NotImplementedError


class TliParams(_Params):
    """The paper's text-latent interpolation: h += scale·(1−2α)(T_A − T_B), α = min(i / (λ + 1), 1) at query i."""

    name: Literal["tli"] = "tli"
    scale: float = Field(1.0, gt=0, description="factor on the steering delta")
    layers: tuple[int, ...] | None = Field(None, description="steered layers (0 = text embeddings); None = all but the first")
    lam: int | None = Field(None, gt=0, description="λ in policy queries; None = the composition's, else searched")

    schedule: ClassVar[bool] = True
    uses_latents: ClassVar[bool] = True
    op: ClassVar[str] = "add"  # TextSteering's mode, and the word keys and descriptions have always used

    def key(self, driver: str) -> str:
        return f"{driver}:{self.op}:scale={self.scale:g}:layers={_layers(self.layers)}"

    def describe(self, latents_file: str = "") -> str:
        lam = "λ" if self.lam is None else str(self.lam)
        return f"latents({self.op}, scale={self.scale:g}, layers={_layers(self.layers)}, lam={lam}, file={latents_file})"


class ReplaceParams(TliParams):
    """Text-latent replacement: h := (1−α)T_A + αT_B at the steered layers (the interpolation's other form)."""

    name: Literal["replace"] = "replace"
    op: ClassVar[str] = "replace"


class PromptSwitchParams(_Params):
    """The policy prompted with A's instruction until query λ, then with B's."""

    name: Literal["prompt-switch"] = "prompt-switch"
    lam: int | None = Field(None, ge=0, description="query of the switch; None = the composition's λ, else searched")

    schedule: ClassVar[bool] = True

    def key(self, driver: str) -> str:
        return f"{driver}:prompt-switch"  # the switch query is the row's λ

    def describe(self, latents_file: str = "") -> str:
        return f"prompt_switch(q={'λ' if self.lam is None else self.lam})"


class RelabelParams(_Params):
    """A's instruction with the composed object named as A's object until it is lifted, then B's as B's."""

    name: Literal["relabel"] = "relabel"
    lift_m: float = Field(RELABEL_LIFT_M, gt=0, description="rise (m) above the object's lowest height that hands "
                          "over to B (notebook/results.md §27: 3 and 8 cm switch too early or too late)")
    backdrop: bool = Field(False, description="in B, the policy sees B's base scene (its first frame) around the "
                           "held object and the composed target (notebook/results.md §28)")
    grasp_map: GraspMapping = Field("off", description="'a': in A, the composed object is shown at A's grasp and "
                                    "the stopped fingers as A's originals held theirs; 'ab': in B too, as B's (§30)")
    hide_a_object: bool = Field(False, description="in A, hide the scene's own instance of A's object")

    def key(self, driver: str) -> str:
        return f"{driver}:relabel:lift={self.lift_m:g}" + "".join(f":{part}" for part in self._parts())

    def describe(self, latents_file: str = "") -> str:
        return f"relabel(lift={self.lift_m:g}" + "".join(f", {part}" for part in self._parts()) + ")"

    def _parts(self) -> list[str]:
        return [p for p, on in (("backdrop=b", self.backdrop), (f"grasp={self.grasp_map}", self.grasp_map != "off"),
                                ("hide=a", self.hide_a_object)) if on]


class GraspSwitchParams(_Params):
    """A's instruction until the hand has closed on something and risen `lift_m`, then B's: proprioception only."""

    name: Literal["grasp-switch"] = "grasp-switch"
    lift_m: float = Field(RELABEL_LIFT_M, gt=0, description="rise (m) of the hand, its fingers stopped on something, "
                          "that hands over to B (relabel's rise, measured on the hand instead of the object)")

    def key(self, driver: str) -> str:
        return f"{driver}:grasp-switch:lift={self.lift_m:g}"

    def describe(self, latents_file: str = "") -> str:
        return f"grasp_switch(lift={self.lift_m:g})"


class NoneParams(_Params):
    """No steering: the policy on the composed instruction (the ablation of steering)."""

    name: Literal["none"] = "none"

    def key(self, driver: str) -> str:
        return f"{driver}:none"

    def describe(self, latents_file: str = "") -> str:
        return "none"


_MODELS = (TliParams, ReplaceParams, PromptSwitchParams, RelabelParams, GraspSwitchParams, NoneParams)
Strategy = Annotated[Union[_MODELS], Field(discriminator="name")]
PARAMS: dict[str, type[_Params]] = {m.model_fields["name"].default: m for m in _MODELS}
_ADAPTER: TypeAdapter = TypeAdapter(Strategy)


def _layers(layers: tuple[int, ...] | None) -> str:
    return "1.." if layers is None else ",".join(map(str, layers))


def strategy_named(name: str, settings: dict[str, Any] | None = None) -> Strategy:
    """The strategy `name` with `settings` ({parameter: value}); a ValueError naming the choices otherwise."""
    if name not in PARAMS:
        raise ValueError(f"unknown steering strategy {name!r}; choose one of {', '.join(PARAMS)}")
    params = [k for k in PARAMS[name].model_fields if k != "name"]
    for key in settings or {}:
        if key not in params:
            raise ValueError(f"steering strategy {name!r} has no parameter {key!r}; its parameters: "
                             f"{', '.join(params) or 'none'}")
    try:
        return _ADAPTER.validate_python({**(settings or {}), "name": name})
    except ValidationError as exc:
        raise ValueError(f"steering strategy {name!r}: {exc.errors()[0]['loc'][-1]}: {exc.errors()[0]['msg']}") from None


def parse_settings(items: Sequence[str], prefix: str = "strategy.") -> dict[str, str]:
    """{KEY: VALUE} of command-line words `strategy.KEY=VALUE` (lists comma-separated: `strategy.layers=1,2`)."""
    out = {}
    for item in items:
        key, sep, value = (part.strip() for part in item.partition("="))
        if not sep or not key.startswith(prefix) or key == prefix:
            raise ValueError(f"setting {item!r} is not {prefix}KEY=VALUE (e.g. {prefix}scale=2, {prefix}layers=1,2)")
        out[key[len(prefix):]] = value
    return {k: tuple(v.split(",")) if k == "layers" else v for k, v in out.items()}


def probe_list(text: str, settings: dict[str, Any] | None = None) -> tuple[Strategy, ...]:
    """Strategies of a probe list `NAME[:KEY=VALUE...],...` (e.g. `tli,relabel,relabel:backdrop=true,none`);
    `settings` go to each listed strategy that has the parameter, and must fit at least one."""
    settings = settings or {}
    items = [item.strip() for item in text.split(",") if item.strip()]
    if len(items) < 2:
        raise ValueError(f"a probe compares strategies: list two or more, comma-separated (got {text!r}); "
                         f"choose from {', '.join(PARAMS)}")
    unused = set(settings)
    out = []
    for item in items:
        name, *pairs = item.split(":")
        if name not in PARAMS:
            raise ValueError(f"unknown steering strategy {name!r} in probe {text!r}; choose one of {', '.join(PARAMS)}")
        own = {k: v for k, v in settings.items() if k in PARAMS[name].model_fields}
        unused -= set(own)
        for pair in pairs:
            key, sep, value = pair.partition("=")
            if not sep:
                raise ValueError(f"probe item {item!r}: {pair!r} is not KEY=VALUE")
            own[key] = value
        out.append(strategy_named(name, own))
    if unused:
        raise ValueError(f"no probed strategy has parameter(s) {', '.join(sorted(unused))}: probe {text!r}")
    return tuple(out)


def parse_key(key: str) -> tuple[str, Strategy]:
    """(driver, strategy) of a steering key (`key`), as rows written by this or an earlier version hold it."""
    driver, _, rest = key.partition(":")
    kind, *parts = rest.split(":")
    values = dict(part.partition("=")[::2] for part in parts)
    if kind in ("add", "replace"):
        layers = values.get("layers", "1..")
        return driver, strategy_named("tli" if kind == "add" else "replace", {
            "scale": float(values.get("scale", 1)), "layers": None if layers == "1.." else tuple(map(int, layers.split(",")))})
    if kind == "relabel":
        return driver, strategy_named("relabel", {
            "lift_m": float(values.get("lift", RELABEL_LIFT_M)), "backdrop": values.get("backdrop") == "b",
            "grasp_map": values.get("grasp", "off"), "hide_a_object": values.get("hide") == "a"})
    if kind == "grasp-switch":
        return driver, strategy_named(kind, {"lift_m": float(values.get("lift", RELABEL_LIFT_M))})
    if kind in ("none", "prompt-switch") and not parts:
        return driver, strategy_named(kind)
    raise ValueError(f"steering key {key!r} names no steering strategy ({', '.join(PARAMS)})")
