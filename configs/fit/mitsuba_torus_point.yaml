# Mitsuba 3 render (shared/data/mitsuba_dev/torus_point_diffuse): a torus tilted 55° whose near tube hides the far tube's inner side (a depth step across the hole), 8 point lights (d=5, polar 35), cast shadows.
# Pinhole camera, 8 lights, diffuse (Lambertian), albedo 0.6, 128x128.
# Fitted as a capture comes (images, mask, scene.json; the truth files only for the metrics).
# Start: the working distance estimated from the images, near-light least squares +
# integration; then an L2 warm start and the Geman-McClure loss.  Every neighbour pair is
# differenced (model.discontinuities: detect cuts the detected steps; docs/model.md, Depth
# discontinuities; on this torus it has not paid, docs/limitations.md).
#   sfs-jax fit configs/fit/mitsuba_torus_point.yaml --out runs/mitsuba_torus_point
data:
  format: mitsuba
  path: ../../../shared/data/mitsuba_dev/torus_point_diffuse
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
  dir: runs/mitsuba_torus_point
