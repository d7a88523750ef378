# A partial config: every field left out keeps its default (see patchrecon/config.py, where each
# field is documented). Use it with
#   patchrecon run IMAGES OUT --config examples/03_custom_config.yaml [--set fusion.conf_threshold=0.4]
# Every run writes the fully resolved config to OUT/config.yaml: rerun a result with --config OUT/config.yaml.
sfm:
  max_image_size: 1600        # photos are downscaled to this longest side for feature extraction
  matcher: auto               # exhaustive / sequential / spatial, chosen by the number of photos
views:
  num_sources: 8              # ranked source views kept per view
selfsup:
  steps: 60                   # self-supervised adaptation on the scene's own photos
  max_minutes: 5.0
depth:
  max_image_size: 800         # depth maps at this longest side
fusion:
  conf_threshold: 0.4         # keep more of the weakly textured pixels
  max_depth_error: 0.01       # relative depth agreement between views
mesh:
  depth: 9                    # Poisson octree depth
