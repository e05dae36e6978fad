"""Synthetic training data: demo objects, scene samplers, renderers and the BOP writer.

* :mod:`~torchvision_pose.render.demo_objects`: built-in procedurally generated textured meshes;
* :mod:`~torchvision_pose.render.scenes`: ``tabletop`` and ``full`` scene samplers;
* :mod:`~torchvision_pose.render.backends`: the OpenGL (headless EGL) and ray-casting renderers;
* :mod:`~torchvision_pose.render.synth`: :func:`generate_bop_dataset`, a complete BOP dataset.

See ``docs/rendering.md``. Importing this package imports torch (through
:mod:`torchvision_pose.objects`) and trimesh, which itself imports embreex when it is installed;
moderngl is imported only when an OpenGL renderer is created (:func:`create_renderer` with
``backend="gl"`` or ``"auto"``).
"""

from torchvision_pose.render.backends import (
    RenderMesh,
    RenderOutput,
    Renderer,
    Silhouette,
    create_renderer,
    projection_from_K,
)
from torchvision_pose.render.backgrounds import ImageFolder, procedural_texture
from torchvision_pose.render.demo_objects import DEMO_OBJECT_NAMES, demo_meshes, demo_objects
from torchvision_pose.render.meshes import load_mesh_folder, mesh_diameter
from torchvision_pose.render.scenes import (
    SAMPLERS,
    Light,
    Plane,
    Scene,
    SceneObject,
    random_rotation,
    rest_rotations,
    sample_full_scene,
    sample_tabletop_scene,
)
from torchvision_pose.render.synth import SynthResult, generate_bop_dataset

__all__ = [
    "DEMO_OBJECT_NAMES",
    "ImageFolder",
    "Light",
    "Plane",
    "RenderMesh",
    "RenderOutput",
    "Renderer",
    "SAMPLERS",
    "Scene",
    "SceneObject",
    "Silhouette",
    "SynthResult",
    "create_renderer",
    "demo_meshes",
    "demo_objects",
    "generate_bop_dataset",
    "load_mesh_folder",
    "mesh_diameter",
    "procedural_texture",
    "projection_from_K",
    "random_rotation",
    "rest_rotations",
    "sample_full_scene",
    "sample_tabletop_scene",
]
