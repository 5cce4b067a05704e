"""Training and evaluating the reaching-motion models: the cached training set (``dataset``), the
training loop and checkpoints (``train``), evaluation on a split's test set (``evaluate``), the
tracker protocol (``tracker``) and preview pictures (``preview``).

Public entry points: ``train_model``, ``evaluate_models``, ``build_training_set``,
``load_checkpoint``.
"""

from circle_core.training.evaluate import evaluate_models, find_checkpoints
from circle_core.training.train import TrainResult, load_checkpoint, prepare_training_set, train_model

__all__ = ["train_model", "evaluate_models", "find_checkpoints", "TrainResult", "load_checkpoint", "prepare_training_set"]
