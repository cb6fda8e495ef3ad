"""The registered steering strategies (parameters: schemas.steering); see docs/strategies.md."""
from __future__ import annotations

from actvla.policy.controller import PolicyController
from actvla.policy.steering import TextSteering
from actvla.steering import Steered, SteeringStrategy, register
from actvla.synthesis.grasp_switch import GraspSwitchBatch
from actvla.synthesis.lockstep import OneEnv, SteeredPolicyBatch
from actvla.synthesis.relabel import RelabeledPolicyBatch

CAMERA_ONLY = "what a camera-only VLA could be given"


@register
class TextLatentInterpolation(SteeringStrategy):
    """The paper's steering: the text hidden states move from A's mean latents to B's over λ queries."""

    name = "tli"
    changes = "adds scale·(1−2α)(T_A − T_B) to the text hidden states of the steered layers, α: 0 → 1 over λ queries"
    privileged = False
    reads = f"adds text-latent deltas at the text positions: {CAMERA_ONLY}"

    def _text(self, task: Steered) -> TextSteering:
        if task.latents is None:
            raise ValueError(f"strategy {self.name!r} needs the base tasks' text latents (`actvla latents`)")
        p = self.params
        return TextSteering(*task.latents, lam=task.lam, layers=p.layers, mode=p.op, scale=p.scale)

    def batch(self, policy, task, n_execute=None):
        return SteeredPolicyBatch(policy, task.instruction, self._text(task), n_execute)

    def single(self, policy, task, n_execute=None):
        return PolicyController(policy, task.instruction, n_execute=n_execute, steering=self._text(task))


@register
class LatentReplacement(TextLatentInterpolation):
    """The interpolation's other form: the steered layers' text states are replaced by (1−α)T_A + αT_B."""

    name = "replace"
    changes = "replaces the text hidden states of the steered layers by (1−α)T_A + αT_B, α: 0 → 1 over λ queries"
    reads = f"replaces the text hidden states by mean text latents: {CAMERA_ONLY}"


@register
class PromptSwitch(SteeringStrategy):
    """The baseline: A's instruction until query λ, then B's."""

    name = "prompt-switch"
    changes = "the instruction: A's until query λ, then B's"
    privileged = False
    reads = f"switches the instruction from A's to B's at a query: {CAMERA_ONLY}"

    def batch(self, policy, task, n_execute=None):
        return SteeredPolicyBatch(policy, task.base_a, None, n_execute, switch=(task.lam, task.base_b))

    def single(self, policy, task, n_execute=None):
        return PolicyController(policy, task.base_a, n_execute=n_execute, switch=(task.lam, task.base_b))


@register
class Relabel(SteeringStrategy):
    """A's skill on the composed object named as A's object until it is lifted, then B's (actvla.synthesis.relabel)."""

    name = "relabel"
    changes = ("the instruction and the object identities: A's, with the composed object named as A's object, "
               "until it is lifted, then B's; backdrop: in B, B's scene's object poses; grasp_map: the object's "
               "pose and finger state as A's (and B's) originals had them; hide_a_object: A's own object removed")
    privileged = True
    reads = "rewrites the policy's object names and (backdrop, grasp map, hide) poses: privileged state"

    def _args(self, task: Steered, n_execute):
        if task.relabel is None:
            raise ValueError("strategy 'relabel' needs the names it swaps (RelabelNames): plan the composition with it")
        p = self.params
        names = task.relabel if p.backdrop else task.relabel.model_copy(update={"b_scene": None})
        return names, task.base_a, task.base_b, p.lift_m, n_execute

    def batch(self, policy, task, n_execute=None):
        p = self.params
        return RelabeledPolicyBatch(policy, *self._args(task, n_execute), grasp_map=p.grasp_map,
                                    hide_a_object=p.hide_a_object)

    def single(self, policy, task, n_execute=None):
        return OneEnv(self.batch(policy, task, n_execute))


@register
class GraspSwitch(SteeringStrategy):
    """Relabel's hand-over without its simulator reads: A's instruction until the hand has lifted what it grasped
    (its fingers stopped on something, then a rise), then B's (actvla.synthesis.grasp_switch)."""

    name = "grasp-switch"
    changes = "the instruction: A's until the hand, closed on something, has risen lift_m; then B's"
    privileged = False
    reads = f"switches the instruction when proprioception (finger joints, hand height) shows a lifted grasp: {CAMERA_ONLY}"

    def batch(self, policy, task, n_execute=None):
        return GraspSwitchBatch(policy, task.base_a, task.base_b, self.params.lift_m, n_execute)

    def single(self, policy, task, n_execute=None):
        return OneEnv(self.batch(policy, task, n_execute))


@register
class Unsteered(SteeringStrategy):
    """The plain policy on the composed instruction: the ablation of steering."""

    name = "none"
    changes = "nothing: the composed instruction as it is"
    privileged = False
    reads = f"the plain composed instruction: {CAMERA_ONLY}"

    def batch(self, policy, task, n_execute=None):
        return SteeredPolicyBatch(policy, task.instruction, None, n_execute)

    def single(self, policy, task, n_execute=None):
        return PolicyController(policy, task.instruction, n_execute=n_execute)
