# DiLiGenT "ball" (Shi et al. 2016), least-squares baseline only: Woodham photometric stereo
# on the 16-bit images (divided by each light's RGB intensity), normals integrated to depth.
#   sfs-jax fit configs/fit/diligent_ball_baseline.yaml --out runs/diligent_ball_baseline
# Orthographic camera, 96 directional lights from light_directions.txt.
data:
  format: diligent
  path: ../../../shared/data/diligent/ballPNG
model:
  light: data          # DiLiGenT's calibrated directional lights
  reflectance: lambert
fit:
  refine: false        # no LM fit: the least-squares start is the result
output:
  dir: runs/diligent_ball_baseline
