"""Entry points of the `nerfstudio.dataparser_configs` group. Kept light: nerfstudio loads this module
while its own dataparser registry is still importing."""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from .posed_colmap import PosedColmapDataParserConfig

posed_colmap = DataParserSpecification(
    config=PosedColmapDataParserConfig(),
    description="Any posed COLMAP model plus a query list (poses kept in the model's frame and units).",
)
