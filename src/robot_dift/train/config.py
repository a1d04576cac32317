"""The training job's configuration (`TrainConfig` and its parts), defined in `robot_dift.train_config`,
below the presets that resolve into it; re-exported here, where the training code and users import it."""

from robot_dift.train_config import DataConfig, OptimConfig, RunConfig, Stage, TrainConfig

__all__ = ["DataConfig", "OptimConfig", "RunConfig", "Stage", "TrainConfig"]
