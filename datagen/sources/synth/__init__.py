"""A procedural world: textured boxes under a sun, ray cast in numpy, seen as panoramas.

The scene is a street (a road with markings, pavements, rows of facade boxes with window grids,
parked cars and kiosks; sky with a sun disc and clouds; hard shadows) or a hall (floor tiles,
walls with windows, pillars and furniture under ceiling lamps; hard shadows). It exists so that
cross-panorama pairs have exact labels: any pose can be rendered straight from the 3D scene
(`render_pinhole`) and compared with the crop the pipeline cuts from a panorama.

Coordinates are the world frame of `datagen.geometry` (x east, y down, z north); positions are
ENU metres mapped with `geometry.enu_to_world`. The ground (floor) is the plane y = 0.
Textures are analytic and box-filtered by each ray's footprint, so a panorama and a pinhole view
of similar resolution agree and distant detail does not alias.

Modules, each importing only those above it:
    noise     lattice hash, value noise, fbm, box-filtered pulses and bands
    scene     Scene, make_scene (street and hall builders)
    raycast   rays against boxes, ground and hall shell, with conservative cone culling
    textures  facades, road and pavements, props, the hall's shell
    shade     sky, sun and lamps with hard shadows, fog
    camera    render_equirect, render_pinhole
    stage     synth_dataset: panoramas along paths, catalog.csv, synth.json
"""
from datagen.sources.synth.camera import render_equirect, render_pinhole
from datagen.sources.synth.scene import SCENE_KINDS, Scene, make_scene
from datagen.sources.synth.stage import (DEFAULT_ORIGIN, SynthSummary, check_options, load_scenes, scene_for,
                                         synth_dataset, synth_path)

__all__ = ["DEFAULT_ORIGIN", "SCENE_KINDS", "Scene", "SynthSummary", "check_options", "load_scenes",
           "make_scene", "render_equirect", "render_pinhole", "scene_for", "synth_dataset", "synth_path"]
