# Is the pinhole (point-light) model good enough for an LED ring?
#   sfs-jax rig configs/rig/ring.yaml --out runs/rig_ring
# Eight LEDs (diffused domes, modelled as spheres of radius 4 mm) on a ring 300 mm from the
# object, 40 degrees off the optical axis; the object is a ball of radius 50 mm, 400 mm in front
# of the camera.  Units: mm, camera frame (OpenCV: x right, y down, z forward).
ring:
  type: sphere        # sphere | disc | point
  num_lights: 8
  distance: 300.0     # from the object centre
  polar_deg: 40.0     # angle from the optical axis
  radius: 4.0         # light radius R
  falloff: 0.0        # emission exponent e of max(-l.S, 0)^e (0: isotropic); axes aim at the object
object:
  distance: 400.0     # object centre on the optical axis
  radius: 50.0        # its extent: the working volume is this ball
camera:
  size: 32            # pixels of the synthetic fit (fx: object radius at 40 % of the image)
analysis:
  tolerance_deg: 0.5  # the point model is "accurate enough" below this mean normal error
  max_steps: 30
