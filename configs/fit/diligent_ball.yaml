# DiLiGenT "ball" (Shi et al. 2016): the fitter on the 16-bit images, orthographic camera and
# the 96 calibrated directional lights.  Start: Woodham least squares + integration
# (diligent_ball_baseline.yaml is that start alone); then an L2 warm start and the
# Geman-McClure robust loss, with a Blinn-Phong lobe for the ball's highlights.
#   sfs-jax fit configs/fit/diligent_ball.yaml --out runs/diligent_ball
#   (full 612x512; --set data.downsample=2 for a 306x256 run)
data:
  format: diligent
  path: ../../../shared/data/diligent/ballPNG
  # Camera response: the files store I^(1/gamma), I = c^gamma.  DiLiGenT has no separate diffuse
  # reference, so this exponent is the ball calibrating itself: fitted to the ball's own images
  # with normals from the circle fitted to its mask (not Normal_gt), per-light intensities
  # eliminated, by  sfs-jax calibrate response configs/fit/diligent_ball.yaml  (0.896; per channel
  # 0.890/0.898/0.911; the pixels with n.l > 0.6 alone: 0.914).  The ball has highlights: the
  # calibration drops them as outliers.  --set data.gamma=null for the files as stored.
  gamma: 0.896
model:
  light: data            # directional
  reflectance: blinn_phong
  specular: global
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 40
loss:
  data: geman_mcclure
  eta: 0.05              # relative to the median image intensity
  lambda_albedo: 0.01    # weak L2 albedo smoothness: keeps the robust stage's albedo bounded
output:
  dir: runs/diligent_ball
