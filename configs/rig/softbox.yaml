# Three large softboxes (flat discs of radius 150 mm) 600 mm from a 100 mm object: is a point
# light enough?
#   sfs-jax rig configs/rig/softbox.yaml --out runs/rig_softbox
# Units: mm, camera frame (OpenCV: x right, y down, z forward); a disc faces along its axis
# (default: at the object centre).
lights:
  - {type: disc, position: [450.0, 0.0, 300.0], radius: 150.0}
  - {type: disc, position: [-225.0, -390.0, 300.0], radius: 150.0}
  - {type: disc, position: [-225.0, 390.0, 300.0], radius: 150.0, intensity: 400000.0}
object:
  distance: 700.0
  radius: 100.0
camera:
  size: 32
analysis:
  tolerance_deg: 0.5
