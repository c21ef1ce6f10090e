"""Neural controllers and their building blocks (torch; never rclpy).

Public API of the subtask-controller side:

    SubtaskControllerConfig, TeacherConfig, AnalogyConfig, SubtaskTrainingConfig   (config)
    PredictedConv2d, FactorizedPredictedLinear                                      (layers)
    SubtaskController, SubtaskOutput, TeacherNetwork, TeacherBank, TeacherOutput     (subtask_controller)
    AnalogyRegularizer, is_analogy                                                  (analogy)
    save_checkpoint, load_checkpoint, load_model, Checkpoint, CheckpointError       (checkpoint)
"""
from .analogy import AnalogyRegularizer, AnalogySamples, analogy_mask, is_analogy
from .checkpoint import Checkpoint, CheckpointError, load_checkpoint, load_model, save_checkpoint
from .config import AnalogyConfig, SubtaskControllerConfig, SubtaskTrainingConfig, TeacherConfig
from .layers import FactorizedPredictedLinear, PredictedConv2d
from .subtask_controller import (SubtaskController, SubtaskOutput, TeacherBank, TeacherNetwork, TeacherOutput,
                                 stack_observations)

__all__ = [
    "AnalogyConfig", "AnalogyRegularizer", "AnalogySamples", "Checkpoint", "CheckpointError",
    "FactorizedPredictedLinear", "PredictedConv2d", "SubtaskController", "SubtaskControllerConfig",
    "SubtaskOutput", "SubtaskTrainingConfig", "TeacherBank", "TeacherConfig", "TeacherNetwork", "TeacherOutput",
    "analogy_mask", "is_analogy", "load_checkpoint", "load_model", "save_checkpoint", "stack_observations",
]
