"""patchrecon: photos to dense point clouds and meshes with unsupervised PatchMVSNet.

Importing the package has no side effects; every command of the CLI is one call away, e.g.
``patchrecon.pipeline.run(images, out, conf)``.
"""

__version__ = "0.1.0"

from .errors import PatchreconError  # noqa: E402

__all__ = ["PatchreconError", "__version__"]
