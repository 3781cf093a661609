"""flexjax: a differentiable JAX simulator of a 3-PRR manipulator with flexible links.

The library never changes JAX's global configuration: enable float64 yourself with
`jax.config.update("jax_enable_x64", True)` for reference-quality runs.
"""

from flexjax.constants import ModelConstants, model_constants
from flexjax.drive import Drive, Scenario, make_scenario, rigid_drive
from flexjax.kinematics import UnreachableError
from flexjax.params import Geometry, LinkParams, ModalParams, PatchParams, PlantParams, preset
from flexjax.plant import PlantState
from flexjax.rollout import rollout, rollout_batch
from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

__version__ = "0.1.0"

__all__ = [
    "Drive",
    "Geometry",
    "LinkParams",
    "ModalParams",
    "ModelConstants",
    "PaperCircle",
    "PatchParams",
    "PlantParams",
    "PlantState",
    "PointToPoint",
    "RandomSmooth",
    "Scenario",
    "UnreachableError",
    "make_scenario",
    "model_constants",
    "preset",
    "rigid_drive",
    "rollout",
    "rollout_batch",
]
