# Mitsuba 3 render (shared/data/mitsuba_dev/sphere_spot_narrow): a sphere lit by 10 narrow spot lights (beam 8°, cutoff 16°, d=5, polar 30/50), fitted with the spot model (Mitsuba's linear beam profile).
# Pinhole camera, 10 lights, diffuse (Lambertian) sphere, albedo 0.6, 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss.
#   sfs-jax fit configs/fit/mitsuba_sphere_spot.yaml --out runs/mitsuba_sphere_spot
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/sphere_spot_narrow
model:
  light: spot
  reflectance: lambert
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 40
loss:
  data: geman_mcclure
  eta: 0.05          # relative to the median image intensity
output:
  dir: runs/mitsuba_sphere_spot
