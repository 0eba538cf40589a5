"""Every command's options, each declared once as a dataclass field (:mod:`uges_cli.config.schema`).

The CLI builds its options from these classes, recipes and ``--config`` files
are checked against them, and a run saves them as ``config.json``. Importing
this package loads neither torch nor the commands.
"""

from uges_cli.config.collect import CollectCommand, CollectConfig, ImportConfig
from uges_cli.config.eval import EvalConfig
from uges_cli.config.export import ExportConfig, ExportDatasetConfig
from uges_cli.config.info import InfoConfig
from uges_cli.config.mix import MixConfig
from uges_cli.config.report import ReportCommand, ReportOptions
from uges_cli.config.train import TrainConfig

__all__ = ["CollectCommand", "CollectConfig", "ImportConfig", "EvalConfig", "ExportConfig", "ExportDatasetConfig", "InfoConfig", "MixConfig",
           "ReportCommand", "ReportOptions", "TrainConfig"]
