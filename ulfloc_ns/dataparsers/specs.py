"""Entry points of the `nerfstudio.dataparser_configs` group. Kept light: nerfstudio loads this module
while its own dataparser registry is still importing. Loading it also makes a bad dataset end ns-train
(or any ns-* command) with a one-line message and exit status 2 instead of a traceback."""

import sys
from pathlib import Path

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from ..common.errors import report_uncaught

from .cambridge import CambridgeDataParserConfig
from .posed_colmap import PosedColmapDataParserConfig
from .rgbd_scenes import SevenScenesDataParserConfig, TwelveScenesDataParserConfig

report_uncaught(Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "ulfloc_ns")

posed_colmap = DataParserSpecification(
    config=PosedColmapDataParserConfig(),
    description="Any posed COLMAP model plus a query list (poses kept in the model's frame and units).",
)

sevenscenes = DataParserSpecification(
    config=SevenScenesDataParserConfig(),
    description="Microsoft 7-Scenes (original or SfM pseudo ground truth), metres.",
)

twelvescenes = DataParserSpecification(
    config=TwelveScenesDataParserConfig(),
    description="Stanford 12-Scenes (original or SfM pseudo ground truth), metres.",
)

cambridge = DataParserSpecification(
    config=CambridgeDataParserConfig(),
    description="Cambridge Landmarks (PoseNet splits, NVM intrinsics and seed points), metres.",
)
