"""Latents and synthesis stages: their configs and the records they hand on.

λ is counted in policy queries (one query per `n_execute` executed actions; 5 for the
default model): α = min(i / (λ + 1), 1) at query i, so steering has fully moved from A
to B after λ + 1 queries, i.e. (λ + 1) · n_execute control steps (λ = 24: 125 steps at
20 Hz, 6.25 s). How rollouts are steered is a list of strategies (schemas.steering: tli,
replace, prompt-switch, relabel, none); strategies without a λ schedule (relabel, none) record λ = 0.
"""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas.policy import CheckpointRecord
from schemas.recording import RecordingConfig
from schemas.steering import Strategy, TliParams, parse_key


class LatentConfig(BaseModel):
    """Which frames of the original demonstrations the mean text latents average over."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    frames_per_episode: int = Field(120, gt=0, description="first K frames of each episode (published: 120)")
    episodes: int = Field(20, gt=0, description="first N episodes of the task (published: 20); fewer if fewer exist")
    origins: tuple[Literal["scripted", "ingested"], ...] = Field(
        ("scripted", "ingested"), description="datasets searched in order: <workspace>/datasets/<suite>/<origin>"
    )
    batch_size: int = Field(256, gt=0, description="frames per forward pass")


class LatentRecord(BaseModel):
    """One base task's mean text latents: a row of `latents` and a safetensors file."""

    model_config = ConfigDict(frozen=True)

    latent_id: str = Field(description="hash of checkpoint sha256, task, dataset fingerprint, episodes and K")
    checkpoint_id: str
    checkpoint_sha256: str
    suite: str
    instruction: str
    dataset_root: str = Field(description="relative to the workspace")
    dataset_fingerprint: str
    episodes: tuple[int, ...] = Field(description="dataset episode indices averaged over")
    frames: int = Field(description="frames averaged over (≤ episodes × frames_per_episode)")
    frames_per_episode: int
    n_layers: int
    text_len: int
    d_model: int
    path: str = Field(description="safetensors file, relative to the workspace")
    file_sha256: str
    created_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))


Driver = Literal["policy", "scripted"]


class TargetScope(BaseModel):
    """The accepted rollouts a composition's target counts: one iteration chain's, not every chain's of the
    workspace (two chains from different starts record into the same synthetic dataset)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    checkpoints: tuple[str, ...] = Field(description="sha256s of the checkpoints the chain steered, this one included")
    steerings: tuple[str, ...] = Field(
        (), description="steering keys (SynthesisConfig.steering_key) of the chain's rollouts; () = any: two chains "
        "from one start with different steerings (text latents, relabel) keep apart")
    episodes: tuple[tuple[str, int], ...] = Field(
        (), description="(dataset root relative to the workspace, episode index): synthetic episodes the chain's "
        "start was trained on")


class SynthesisConfig(BaseModel):
    """How steered rollouts are generated, filtered and how many are wanted."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    strategies: tuple[Strategy, ...] = Field(
        (TliParams(),), min_length=1, description="steering strategies (schemas.steering); more than one: each "
        "is probed per composition on the same starts (every λ candidate of one with an unset λ) and the best yield "
        "rolls out, a tie going to the one listed first; the budget counts every one")
    lam_candidates: tuple[int, ...] = Field(
        (8, 16, 24, 32), description="λ values probed for a strategy with a λ schedule (tli, replace, "
        "prompt-switch) where neither it nor the composition gives one"
    )
    probe_attempts: int = Field(8, gt=0, description="attempts per probed candidate (strategy and λ)")
    target_per_composition: int | None = Field(
        None, gt=0, description="accepted episodes wanted per composition; None = the base suite's originals per task"
    )
    max_attempts: int = Field(400, gt=0, description="attempt budget per composition, probes included")
    workers: int = Field(2, ge=1, description="local worker processes (1 = in this process)")
    envs_per_worker: int = Field(4, ge=1, description="envs one worker steps in lockstep, one batched forward per query")
    seed: int = Field(0, ge=0, description="attempt k of a (composition, λ) uses env seed seed + k and init "
                      "state (seed + k) mod N")
    step_budget: int | None = Field(None, gt=0, description="override of the suites' budgets; for tests only")
    driver: Driver = Field(
        "policy",
        description="'policy': the steered checkpoint; 'scripted': the scripted demonstrator through the same "
        "workers (an upper bound of the filter's yield, and the accept path in tests)",
    )
    recording: RecordingConfig = RecordingConfig()
    torch_threads: int = Field(1, ge=1)
    target_scope: TargetScope | None = Field(
        None, description="the rollouts the target counts; None = every accepted episode of the composition's dataset")

    @field_validator("lam_candidates")
    @classmethod
    def _positive_candidates(cls, values: tuple[int, ...]) -> tuple[int, ...]:
        if not values or any(v <= 0 for v in values):
            raise ValueError(f"lam_candidates must be a non-empty list of λ > 0 policy queries, got {values}")
        return tuple(dict.fromkeys(values))

    @field_validator("strategies")
    @classmethod
    def _distinct_strategies(cls, values: tuple) -> tuple:
        seen, twice = set(), []
        for v in values:
            ident = (v.key(""), getattr(v, "lam", None))
            twice += [v.key("")[1:]] if ident in seen else []
            seen.add(ident)
        if twice:
            raise ValueError(f"strategies lists the same strategy twice ({', '.join(twice)}): list each once")
        return values

    @property
    def uses_latents(self) -> bool:
        """Whether some strategy reads the base tasks' mean text latents."""
        return any(s.uses_latents for s in self.strategies)

    def steering_key(self, strategy: Strategy | None = None) -> str:
        """What, besides the checkpoint and λ, makes two attempts different (part of the uid): `strategy`'s
        key under this config's driver (default: the first strategy's)."""
        return (strategy or self.strategies[0]).key(self.driver)


class BaseScene(BaseModel):
    """A base task's scene as the policy sees it in its first frame (init state 0): recorder names
    (actvla.sim.naming) and poses."""

    model_config = ConfigDict(frozen=True)

    instances: tuple[str, ...]
    poses: tuple[tuple[float, float, float, float, float, float, float], ...] = Field(
        description="x, y, z, qx, qy, qz, qw of each instance, in the world frame")

    @model_validator(mode="after")
    def _one_pose_each(self) -> "BaseScene":
        if len(self.poses) != len(self.instances):
            raise ValueError(f"{len(self.instances)} instances but {len(self.poses)} poses")
        return self


class BaseGrasps(BaseModel):
    """Strategy relabel with grasp_map: A's object's grasp as A's first frame shows it and the closed hand of A's and
    B's originals (actvla.synthesis.grasp_map)."""

    model_config = ConfigDict(frozen=True)

    a_category: str = Field(description="A's object's category; an object of the same category is not realigned")
    a_offset: tuple[float, float, float] = Field(
        description="A's object's grasp point minus its body origin (m, world frame) in A's first frame")
    a_quat: tuple[float, float, float, float] = Field(description="A's object's orientation there (x, y, z, w)")
    a_held: tuple[float, float] = Field(
        description="median finger joint positions over the frames of A's originals that command the gripper closed")
    b_held: tuple[float, float] = Field(description="the same of B's originals")


class RelabelNames(BaseModel):
    """Strategy relabel: the composed task's moved object and the names A's and B's scenes give their moved objects
    (recorder names, actvla.sim.naming), so A's and B's skills see the composed object as their own."""

    model_config = ConfigDict(frozen=True)

    obj: str = Field(description="the object the composed task moves, as its scene names it")
    a_obj: str = Field(description="the object A's task moves, as A's scene names it")
    b_obj: str = Field(description="the object B's task moves, as B's scene names it")
    target: str = Field(description="the instance the composed task puts its object on or in, as its scene names it")
    b_scene: BaseScene | None = Field(
        None, description="a relabel with backdrop: B's scene, what the policy sees in B but the held object and the target")
    grasp: BaseGrasps | None = Field(None, description="a relabel with grasp_map: how A's and B's originals grasp their objects")


class CompositionPlan(BaseModel):
    """One composition resolved for synthesis: its task, base tasks, latents and target."""

    model_config = ConfigDict(frozen=True)

    composition_id: str
    ood_suite: str
    instruction: str
    base_a_suite: str
    base_a: str
    base_b_suite: str
    base_b: str
    latent_a: str = Field("", description="latent_id of T_A; '' where no strategy reads latents")
    latent_b: str = Field("", description="latent_id of T_B; '' where no strategy reads latents")
    latent_a_path: str = Field("", description="its safetensors file, relative to the workspace")
    latent_b_path: str = ""
    declared_lam: int | None
    target: int = Field(gt=0)
    relabel: RelabelNames | None = Field(None, description="strategy relabel: the instance names it swaps")


class ShardJob(BaseModel):
    """What one worker rolls out: some attempts (indices k) of one (composition, strategy, λ) sequence."""

    model_config = ConfigDict(frozen=True)

    workspace: Path
    checkpoint_dir: Path
    checkpoint_sha256: str
    plan: CompositionPlan
    strategy: Strategy = Field(description="how the attempts are steered (one of cfg.strategies)")
    lam: int = Field(ge=0, description="0 for a strategy without a λ schedule (relabel, none)")
    phase: Literal["probe", "main"]
    attempts: tuple[int, ...] = Field(min_length=1, description="attempt k: env seed cfg.seed + k")
    worker: str = Field(description="shard name; its staged files go to a directory of that name")
    cfg: SynthesisConfig


class SyntheticAttempt(BaseModel):
    """Provenance of one steered attempt: a row of `synthetic_episodes` (joins `episodes` by uid)."""

    model_config = ConfigDict(frozen=True)

    episode_uid: str
    composition_id: str
    ood_suite: str
    task: str
    base_a: str
    base_b: str
    latent_a: str
    latent_b: str
    lam: int
    phase: Literal["probe", "main"]
    attempt: int
    checkpoint_sha256: str
    steering: str
    seed: int
    init_state_id: int
    worker: str
    verdict: str
    reason: str = ""


class LambdaProbe(BaseModel):
    """Yield of one λ candidate on the probe budget (a row of `lambda_probes`)."""

    composition_id: str
    checkpoint_sha256: str
    steering: str
    lam: int
    attempts: int
    accepted: int

    @property
    def yield_rate(self) -> float:
        return self.accepted / self.attempts if self.attempts else 0.0


class CompositionOutcome(BaseModel):
    composition_id: str
    ood_suite: str
    instruction: str
    lam: int = Field(description="0 for unsteered rollouts")
    lam_source: Literal["declared", "config", "search", "unsteered", "relabel", "grasp-switch"]
    steering: str = Field(description="steering key the main attempts ran with (…:none: the plain policy won the search)")
    probes: tuple[LambdaProbe, ...] = ()
    target: int
    accepted: int = Field(description="accepted attempts of this checkpoint, every steering the run probed")
    in_dataset: int = Field(description="accepted episodes of the composition in its dataset that the target counts: "
                            "every checkpoint's, or those of the config's target_scope")
    attempts: int
    new_attempts: int = Field(0, description="attempts this call made; the others were in the manifest before it")
    stopped: Literal["target", "budget"]
    failures: dict[str, int] = Field(
        default_factory=dict, description="rejected attempts by failure mode (actvla.sim.outcome), most frequent first")

    @property
    def lam_label(self) -> str:
        """The strategy that rolled out and its λ, with where the λ came from ('unsteered', 'relabel + backdrop', ...)."""
        _, strategy = parse_key(self.steering)
        if strategy.schedule:
            label = f"{self.lam} ({self.lam_source})"
            return label if strategy.name == "tli" else f"{strategy.name} {label}"
        if strategy.name == "none":
            name = "unsteered"
        elif strategy.name == "relabel":
            name = " + ".join(["relabel"] + [RELABEL_PARTS[p] for p in self.steering.split(":") if p in RELABEL_PARTS])
        else:
            name = strategy.name
        return name if self.lam_source in ("unsteered", strategy.name) else f"{name} ({self.lam_source})"


# the optional parts of a relabel steering key (RelabelParams.key) in words (lam_label)
RELABEL_PARTS = {"backdrop=b": "backdrop", "grasp=a": "grasp map a", "grasp=ab": "grasp map ab", "hide=a": "A object hidden"}


class SynthesisReport(BaseModel):
    """What one `synthesize` call left in the workspace, per composition and per OOD suite."""

    run_id: str
    checkpoint_sha256: str
    compositions: tuple[CompositionOutcome, ...]
    parity: dict[str, float | None] = Field(description="OOD suite -> the most synthetic episodes of one composed task over its base suite's originals per task")

    @property
    def at_target(self) -> bool:
        """Every composition holds its target (as `in_dataset` counts it: the dataset, or the config's
        target_scope): a further pass of synthesis would add nothing."""
        return all(c.in_dataset >= c.target for c in self.compositions)

    def as_table(self) -> str:
        lines = ["| OOD suite | composition | λ | accepted | attempts | in dataset | target | stopped | "
                 "rejected by failure mode |", "|---|---|---:|---:|---:|---:|---:|---|---|"]
        lines += [
            f"| {c.ood_suite} | {c.instruction} | {c.lam_label} | {c.accepted} | {c.attempts} | "
            f"{c.in_dataset} | {c.target} | {c.stopped} | {', '.join(f'{m} {n}' for m, n in c.failures.items())} |"
            for c in self.compositions
        ]
        spent = [c for c in self.compositions if c.stopped == "budget" and c.new_attempts == 0]
        if spent:
            lines += ["", f"{len(spent)} of {len(self.compositions)} compositions made no attempt: their budget was spent "
                      "before this call (max_attempts counts every attempt of a composition on this checkpoint, "
                      "whatever its λ): raise max_attempts to go on."]
        return "\n".join(lines)


class LatentsStage(BaseModel):
    """Parameters of the `latents` flow: which compositions' base tasks, and how to average."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    ood_suites: tuple[str, ...] | None = Field(None, description="composed suites; null = every suite composed")
    tasks: tuple[str, ...] | None = Field(None, description="composed instructions; null = every valid composition")
    config: LatentConfig = LatentConfig()


class SynthesizeStage(BaseModel):
    """Parameters of the `synthesize` flow: which compositions, and how their rollouts are made."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    ood_suites: tuple[str, ...] = Field(("libero_goal_ood",), min_length=1, description="composed suites")
    tasks: tuple[str, ...] | None = Field(None, description="composed instructions; null = every valid composition")
    config: SynthesisConfig = SynthesisConfig()


class ChainRetraining(BaseModel):
    """One iteration's retraining (`actvla.synthesis.iterate.retrain_chain`): the starting checkpoint's recipe
    and seed on its datasets plus the rollouts its chain's checkpoints accepted."""

    checkpoint: CheckpointRecord
    recorded: bool = Field(description="a run before trained it (matched by the episodes it took): nothing trained")
    at_target: bool = Field(description="every composition of the pass holds its target among the chain's own rollouts")


class SynthesisIteration(BaseModel):
    """One pass of `actvla.synthesis.iterate`: a checkpoint's steered rollouts, and the checkpoint retrained on them."""

    iteration: int = Field(ge=1)
    checkpoint_id: str = Field(description="the steered policy")
    synthesis: SynthesisReport
    retrained: str | None = Field(description="checkpoint id of the recipe retrained on the data after this pass; "
                                  "None when the pass accepted nothing (the next one would steer the same policy)")


class IterationsReport(BaseModel):
    """Synthesis iterations from one checkpoint, and why they stopped."""

    iterations: tuple[SynthesisIteration, ...]
    stopped: Literal["parity", "no_yield", "iterations"] = Field(
        description="parity: every composition reached its target; no_yield: an iteration accepted nothing; "
        "iterations: the number asked for ran")
    final_checkpoint: str = Field(description="directory of the last retrained checkpoint (arm (c)), or of the "
                                  "starting one when no iteration accepted anything")

    def as_table(self) -> str:
        """Accepted / attempts per composition and iteration, then what the dataset holds against the target."""
        heads = [f"iteration {it.iteration} (`{it.checkpoint_id}`)" for it in self.iterations]
        lines = ["| OOD suite | composition | " + " | ".join(heads) + " | in dataset | target |",
                 "|---|---|" + "---:|" * (len(heads) + 2)]
        last = {c.composition_id: c for c in self.iterations[-1].synthesis.compositions}
        for cid, c in last.items():
            cells = []
            for it in self.iterations:
                o = next((x for x in it.synthesis.compositions if x.composition_id == cid), None)
                cells.append("—" if o is None else f"{o.accepted}/{o.attempts}")
            lines.append(f"| {c.ood_suite} | {c.instruction} | " + " | ".join(cells) + f" | {c.in_dataset} | {c.target} |")
        why = {"parity": "every composition is at its target", "no_yield": "the last iteration accepted nothing",
               "iterations": "the iterations asked for ran"}[self.stopped]
        lines += ["", f"Stopped: {why}. Final checkpoint: {self.final_checkpoint}"]
        return "\n".join(lines)
