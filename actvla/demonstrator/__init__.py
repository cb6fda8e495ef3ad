"""Scripted demonstrations (the stand-in for teleoperation) for pick-and-place LIBERO tasks."""
from actvla.demonstrator.collect import collect
from actvla.demonstrator.controller import Motion, Phase, ScriptedDemonstrator
from actvla.sim.goal import PickPlaceGoal, UnsupportedTaskError, parse_goal

__all__ = ["collect", "Motion", "Phase", "PickPlaceGoal", "ScriptedDemonstrator", "UnsupportedTaskError", "parse_goal"]
