# UW photometric-stereo images (S. Seitz's course), object "owl": an owl figurine (no ground truth).
# 12 images 512x340 (8-bit TGA), orthographic camera, 12 directional lights calibrated from
# the chrome sphere (lights.txt).  Start: Woodham least squares + integration; then an L2
# warm start and the Geman-McClure robust loss against shadows and highlights.
#   sfs-jax fit configs/fit/uw_owl.yaml --out runs/uw_owl
data:
  format: uw_psm
  path: ../../../shared/data/uw_psm
  object: owl
  # Camera response: none (linear).  The grey sphere of the same set is the reference, but its
  # calibrated exponent is not stable (1.112 with n.l > 0.2, 1.012 with n.l > 0.6; see uw_gray.yaml),
  # so it is not applied here as a camera property.
model:
  light: data          # directional
  reflectance: lambert
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 40
loss:
  data: geman_mcclure
  eta: 0.05            # relative to the median image intensity
  lambda_albedo: 0.01  # a weak L2 albedo smoothness prior: without it a few pixels' albedo runs away
                       # (to ~1e25) in the robust stage, where the bounded Geman-McClure cost gives
                       # pixels whose residuals are all outliers no pull back
output:
  dir: runs/uw_owl
