"""The reaching-motion models: the paper's Transformer (``transformer``; NO-SCENE is the same
model without scene features), GOAL's MNet baseline (``goal_mnet``), the losses (``losses``) and
the typed configs (``config``)."""

from circle_core.models.config import MODELS, RunConfig

__all__ = ["MODELS", "RunConfig"]
