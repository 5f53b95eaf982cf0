# Mitsuba 3 render (shared/data/mitsuba_dev/heightfield_interreflection): a dented heightfield, albedo 0.8, 8 point lights (d=4, polar 40), path-traced with up to 16 bounces.
# Pinhole camera, 8 lights, diffuse (Lambertian), 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss, alternated with the
# interreflection of the fitted depth and albedo (predict, subtract, refit; docs/model.md,
# Interreflection).
#   sfs-jax fit configs/fit/mitsuba_heightfield_interreflection.yaml --out runs/mitsuba_heightfield_interreflection
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/heightfield_interreflection
model:
  light: data
  reflectance: lambert
  interreflection: one_bounce
fit:
  refine: true
  solver: lm
  init: baseline
  max_steps: 40
loss:
  data: geman_mcclure
  eta: 0.05          # relative to the median image intensity
output:
  dir: runs/mitsuba_heightfield_interreflection
