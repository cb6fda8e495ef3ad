"""How episodes are written to LeRobot v3 datasets, and what an ingest registered."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

CAMERA_NAMES = ("agentview", "robot0_eye_in_hand")
FPS = 20  # LIBERO's control rate
# each camera's dataset feature, as the public LeRobot LIBERO datasets name them
IMAGE_KEYS = {"agentview": "observation.images.image", "robot0_eye_in_hand": "observation.images.wrist_image"}


class RecordingConfig(BaseModel):
    """Storage choices of a recorded dataset.

    ``cameras=()`` records a state-only dataset (no image features, no rendering needed):
    the fast path for CPU experiments with state-reading policies.
    """

    model_config = ConfigDict(frozen=True)

    image_size: int = Field(default=128, gt=0, le=1024, description="square camera images, pixels per side")
    cameras: tuple[Literal["agentview", "robot0_eye_in_hand"], ...] = Field(
        default=CAMERA_NAMES, description="LIBERO cameras to record; empty = state-only dataset"
    )
    storage: Literal["video", "image"] = Field(
        default="video", description="video = AV1 MP4 through PyAV (measured smaller and faster); image = PNG in parquet"
    )
    streaming_encoding: bool = Field(
        default=True, description="encode video while frames arrive (fastest; also works inside daemonic workers)"
    )
    render_profile: Literal["fast", "stock"] = Field(
        default="fast",
        description="fast = simplified render copy of the scene (~25x faster on a CPU, see docs/benchmarks.md); "
        "stock = robosuite's own renderer",
    )
    camera_keys: tuple[str, ...] = Field(
        default=(), description="the dataset feature name of each of `cameras`, in order; () = IMAGE_KEYS. A policy "
        "trained on data that names them otherwise (a LeRobot checkpoint's) records its names")
    fps: int = Field(default=FPS, gt=0, description="the dataset's fps label (LIBERO steps at 20 Hz); a LeRobot "
                     "checkpoint's synthetic episodes carry the label of the dataset it was trained on")

    @field_validator("cameras")
    @classmethod
    def _no_duplicates(cls, cameras: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras lists a camera twice: {cameras}")
        return cameras

    @model_validator(mode="after")
    def _one_key_per_camera(self) -> "RecordingConfig":
        if self.camera_keys and (len(self.camera_keys) != len(self.cameras) or len(set(self.camera_keys)) != len(self.cameras)):
            raise ValueError(f"camera_keys {self.camera_keys} must name each of the cameras {self.cameras} once, "
                             "in order (or be empty for the default names)")
        return self

    def image_key(self, camera: str) -> str:
        """The dataset feature that holds `camera`'s images."""
        return self.camera_keys[self.cameras.index(camera)] if self.camera_keys else IMAGE_KEYS[camera]


STATE_ONLY = RecordingConfig(cameras=())  # what state-reading policies see and blind rollouts record


class IngestResult(BaseModel):
    """What `ingest_lerobot_dataset` registered."""

    suite: str
    repo_id: str
    dataset_root: str = Field(description="relative to the workspace")
    episodes: int
    frames: int
    tasks: tuple[str, ...]
    renamed_features: dict[str, str] = Field(default_factory=dict, description="source name -> our name")
    already_ingested: bool = False
    content_sha256: str = Field(description="the source's identity: its data parquet files and meta, hashed")
    unregistered_tasks: tuple[str, ...] = Field(
        default=(), description="instructions the suite did not have, entered as new tasks on request")
    trainable_presets: tuple[str, ...] = Field(description="training presets whose model finds every feature it needs")
    training_note: str = Field(description="which policies can train on the dataset, or what they miss")

    def summary(self) -> str:
        """What the CLI prints: where the episodes went, from which source, and who can train on them."""
        verb = "already ingested" if self.already_ingested else "ingested"
        lines = [f"{self.repo_id}: {verb} as {self.dataset_root} ({self.episodes} episodes, {self.frames} frames, "
                 f"{len(self.tasks)} tasks of {self.suite}; content sha256 {self.content_sha256[:12]})"]
        if self.renamed_features:
            lines.append("renamed features: " + ", ".join(f"{a} -> {b}" for a, b in self.renamed_features.items()))
        if self.unregistered_tasks:
            lines.append(f"new tasks of {self.suite} (no BDDL file): " + "; ".join(self.unregistered_tasks))
        lines.append(self.training_note)
        return "\n".join(lines)
