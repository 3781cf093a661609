"""flexjax: a differentiable JAX simulator of a 3-PRR manipulator with flexible links.

The library never changes JAX's global configuration: enable float64 yourself with
`jax.config.update("jax_enable_x64", True)` for reference-quality runs.
"""

from flexjax.bound.qp import Front, MemberQP
from flexjax.bound.sweep import SetFloor, bound_front, bound_set, set_efforts, set_floor
from flexjax.constants import ModelConstants, model_constants
from flexjax.drive import Drive, SampledMotion, rigid_drive, sample_motion
from flexjax.kinematics import UnreachableError
from flexjax.loop import Controller, LoopState, Measurement, Sample, SensorNoise, control_step
from flexjax.objective import ObjectiveWeights
from flexjax.params import Geometry, LinkParams, ModalParams, PatchParams, PlantParams, preset
from flexjax.plant import Plant, PlantState
from flexjax.randomize import PlantSpread
from flexjax.rollout import rollout, rollout_batch
from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

__version__ = "0.2.0"

__all__ = [
    "Controller",
    "Drive",
    "Front",
    "Geometry",
    "LinkParams",
    "LoopState",
    "Measurement",
    "MemberQP",
    "ModalParams",
    "ModelConstants",
    "ObjectiveWeights",
    "PaperCircle",
    "PatchParams",
    "Plant",
    "PlantParams",
    "PlantSpread",
    "PlantState",
    "PointToPoint",
    "RandomSmooth",
    "Sample",
    "SampledMotion",
    "SensorNoise",
    "SetFloor",
    "UnreachableError",
    "bound_front",
    "bound_set",
    "control_step",
    "model_constants",
    "preset",
    "rigid_drive",
    "rollout",
    "rollout_batch",
    "sample_motion",
    "set_efforts",
    "set_floor",
]
