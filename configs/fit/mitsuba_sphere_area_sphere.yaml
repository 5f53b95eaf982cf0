# Mitsuba 3 render (shared/data/mitsuba_dev/sphere_area_r0.3): a sphere lit by 8 sphere area lights (R=1.5, d=5, polar 55), fitted with the sphere-light model at the data's radius.
# Pinhole camera, 8 lights, diffuse (Lambertian) sphere/heightfield, albedo 0.6, 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss.
#   sfs-jax fit configs/fit/mitsuba_sphere_area_sphere.yaml --out runs/mitsuba_sphere_area_sphere
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/sphere_area_r0.3
model:
  light: sphere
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
  dir: runs/mitsuba_sphere_area_sphere
