# The partial-depth prior on a generated scene, in about a minute on a laptop CPU:
#   sfs-jax fit configs/fit/depth_prior_demo.yaml --out runs/depth_prior_demo
# A 64x64 heightfield (median depth ~4.97) with a blob albedo under 8 directional lights seen by
# a pinhole camera, 0.5% Gaussian noise.  Directional lights do not observe the depth scale
# (scaling the depth map changes no image), so a fit keeps the scale it starts from: here a
# start at depth 6.0, 21% too far.  The true depth sampled at 1% of the mask pixels (27 known
# depths, with 0.002 noise, as a sparse depth sensor would give) moves the start onto them and
# holds the scale through the fit.  report.json's depth_prior says how many known depths were
# used and the fit's RMSE against them (0.002, the sensor noise); metrics.depth_rel_rmse is 2e-4
# here against 0.21 with `--set depth_prior=null` (the normals are the same, 0.38 deg, either way).  A real sensor map: depth_prior: {path: sensor.npy, weights: conf.npy}.
data:
  format: synthetic
  scene: heightfield
  size: 64
  num_lights: 8
  light_type: directional
  light_polar_deg: 40.0
  albedo: blobs
  noise: 0.005
  seed: 0
model:
  light: directional
  reflectance: lambert
fit:
  refine: true
  solver: lm
  init: baseline
  init_depth: 6.0    # the guess of the object's distance (the truth's median is ~4.97)
  max_steps: 30
loss:
  data: geman_mcclure
  eta: 0.05          # relative to the median image intensity
depth_prior:
  fraction: 0.01     # synthetic data: sample the true depth at 1% of the mask pixels
  noise: 0.002       # in depth units
  seed: 0
  weight: 100.0      # per known pixel, against one pixel's data residuals
output:
  dir: runs/depth_prior_demo
