# Mitsuba 3 render (shared/data/mitsuba_dev/heightfield_point_diffuse): a heightfield lit by 8 point lights (d=4, polar 40).
# Pinhole camera, 8 lights, diffuse (Lambertian) sphere/heightfield, albedo 0.6, 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss.
#   sfs-jax fit configs/fit/mitsuba_heightfield_point.yaml --out runs/mitsuba_heightfield_point
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/heightfield_point_diffuse
model:
  light: data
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
  dir: runs/mitsuba_heightfield_point
