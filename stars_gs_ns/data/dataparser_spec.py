"""nerfstudio entry point for the ``stars-colmap`` dataparser.

Registered in pyproject under ``nerfstudio.dataparser_configs``. nerfstudio loads this module while
``nerfstudio.configs.dataparser_configs`` is being imported (which the datamanager modules import), so
this module must not import any datamanager module (circular import); it only needs the dataparser.
"""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from stars_gs_ns.data.dataparser import StarsColmapDataParserConfig

stars_colmap = DataParserSpecification(
    config=StarsColmapDataParserConfig(),
    description=(
        "COLMAP (sparse/0 or colmap/sparse/0, binary or text) with SfM point ids and track lengths, "
        "a track-length filter (--tau-track) and non-interactive image downscaling"
    ),
)
