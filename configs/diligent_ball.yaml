# DiLiGenT "ball" (Shi et al. 2016): the fitter on the 16-bit images, orthographic camera and
# the 96 calibrated directional lights.  Start: Woodham least squares + integration
# (diligent_ball_baseline.yaml is that start alone); then an L2 warm start and the
# Geman-McClure robust loss, with a Blinn-Phong lobe for the ball's highlights.
#   sfs-jax fit configs/diligent_ball.yaml --out runs/diligent_ball
#   (full 612x512; --set data.downsample=2 for a 306x256 run)
data:
  format: diligent
  path: ../../shared/data/diligent/ballPNG
model:
  light: data            # directional
  reflectance: blinn_phong
  specular: global
fit:
  method: lm
  solver: lm
  init: baseline
  max_steps: 40
loss:
  data: geman_mcclure
  eta: 0.05              # relative to the median image intensity
  lambda_albedo: 0.01    # weak L2 albedo smoothness: keeps the robust stage's albedo bounded
output:
  dir: runs/diligent_ball
