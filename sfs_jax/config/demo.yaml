# A real fit of a generated scene, in well under a minute on a laptop CPU:
#   sfs-jax fit --demo   (the file: sfs_jax/config/demo.yaml, shipped with the package)
# An 64x64 heightfield with a blob albedo, lit by a ring of 8 near point lights (LED ring),
# 0.5% Gaussian noise; depth and albedo fitted from the least-squares + integration start
# with an L2 warm start and then the Geman-McClure robust loss.
data:
  format: synthetic
  scene: heightfield
  size: 64
  num_lights: 8
  light_type: point
  light_distance: 5.0
  light_polar_deg: 40.0
  albedo: blobs
  noise: 0.005
  seed: 0
model:
  light: point
  reflectance: lambert
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 30
loss:
  data: geman_mcclure
  eta: 0.05          # relative to the median image intensity
  lambda_albedo: 0.0
output:
  dir: runs/demo
