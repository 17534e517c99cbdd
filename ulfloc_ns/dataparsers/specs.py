"""Entry points of the `nerfstudio.dataparser_configs` group. Kept light: nerfstudio loads this module
while its own dataparser registry is still importing."""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from .cambridge import CambridgeDataParserConfig
from .posed_colmap import PosedColmapDataParserConfig
from .rgbd_scenes import SevenScenesDataParserConfig, TwelveScenesDataParserConfig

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
