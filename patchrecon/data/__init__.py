"""Training samples: a reference view, its N sources, and the best source with *its* N sources.

Where scenes come from (``find_scenes``): a patchrecon workspace or a synthetic-generator scene
(``scene.json`` + ``images/``), an MVSNet-format scene (``cams/`` + ``pair.txt`` + ``images/`` or
``blended_images/``: BlendedMVS, ETH3D, Tanks and Temples, the DTU test layout), the DTU training
layout (``Cameras/`` + ``Rectified/scan*``), or a folder holding several of those. Only images,
cameras, pairs and depth ranges are read: no ground-truth depth is ever opened.

A sample (``MVSDataset[i]``) is a dict of tensors, V = 1 + num_sources::

    images (V, 3, H, W) float32 in [0, 1]   view 0 = reference, then its sources (best first)
    K (V, 3, 3)                             intrinsics at the sample's resolution (crop applied)
    cam_from_world (V, 4, 4)                world→camera
    depth_min, depth_max ()                 the reference's depth range
    best_images, best_K, best_cam_from_world, best_depth_min, best_depth_max
                                            the same for the best source (best_images[0] is images[1])
    scene_index, ref_index ()               int64, where the sample came from

Images are resized (longest side ≤ ``max_image_size``, intrinsics via ``scene.scale_K``) and cropped
to (height, width), multiples of 32; the reference crop is random, every other view's crop is
centred on where the reference crop's centre at mid-range depth projects (so the views overlap).
"""

from .dataset import (
    MVSDataset,
    backproject,
    build_dataset,
    check_size,
    crop_view,
    project,
    read_image,
    resize_scale,
    resize_view,
)
from .scenes import (
    SceneData,
    find_scenes,
    fit_K_to_image,
    geometric_sources,
    pick_sources,
    prepare_scene,
    read_dtu_training,
    read_mvsnet_scene,
    read_workspace,
)

__all__ = ["MVSDataset", "SceneData", "backproject", "build_dataset", "check_size", "crop_view",
           "find_scenes", "geometric_sources", "pick_sources", "prepare_scene", "project",
           "read_dtu_training", "read_image", "read_mvsnet_scene", "read_workspace", "resize_scale",
           "resize_view", "fit_K_to_image"]
