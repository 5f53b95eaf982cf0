# UW photometric-stereo images (S. Seitz's course), object "gray": a grey sphere (nearly matte: a faint lobe); ground-truth normals from the sphere fitted to its mask.
# 12 images 512x340 (8-bit TGA), orthographic camera, 12 directional lights calibrated from
# the chrome sphere (lights.txt).  Start: Woodham least squares + integration; then an L2
# warm start and the Geman-McClure robust loss against shadows and highlights.
#   sfs-jax fit configs/fit/uw_gray.yaml --out runs/uw_gray
data:
  format: uw_psm
  path: ../../../shared/data/uw_psm
  object: gray
  # Camera response: none (linear).  sfs-jax calibrate response configs/fit/uw_gray.yaml (this grey
  # sphere, normals from the circle fitted to its mask) gives gamma 1.112 with n.l > 0.2 but 1.012
  # with n.l > 0.6 (0.94 with n.l > 0.7): no single exponent, so no power-law camera property - the
  # shading is not a power of n.l (a response with a shoulder, or the light model; the sphere's
  # residual barely drops, 0.0368 -> 0.0345).  With data.gamma: 1.112 least squares got worse
  # (5.97 deg against 5.86; benchmarks/real_data.py row uw_gray@2_gamma).
model:
  light: data          # directional
  # the grey sphere shows a faint lobe (the Blinn-Phong start estimates s 0.05-0.07): with a
  # global lobe 3.93 deg at 512x340 against 4.18 deg Lambertian (least squares 6.06)
  reflectance: blinn_phong
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 40
  # fitted at 256x170 first: started at full resolution the Blinn-Phong fit folds the dimly lit
  # bottom of the sphere (10.5 deg mean); the half-resolution fit does not (3.7 deg)
  coarse_to_fine: 1
loss:
  data: geman_mcclure
  eta: 0.05            # relative to the median image intensity
  lambda_albedo: 0.01  # a weak L2 albedo smoothness prior: without it a few pixels' albedo runs away
                       # (to ~1e25) in the robust stage, where the bounded Geman-McClure cost gives
                       # pixels whose residuals are all outliers no pull back
output:
  dir: runs/uw_gray
