# Mitsuba 3 render (shared/data/mitsuba_dev/sphere_area_r0.3): the sphere_area_r0.3 images fitted with point lights at the sphere lights' centres (the R=0 model): the comparison for mitsuba_sphere_area_sphere.yaml.
# Pinhole camera, 8 lights, diffuse (Lambertian) sphere/heightfield, albedo 0.6, 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss.
#   sfs-jax fit configs/fit/mitsuba_sphere_area_point.yaml --out runs/mitsuba_sphere_area_point
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/sphere_area_r0.3
model:
  light: point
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
  dir: runs/mitsuba_sphere_area_point
