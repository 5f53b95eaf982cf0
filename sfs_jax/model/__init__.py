"""The forward model (docs/model.md): the camera, depth to normals, the lights, reflectance and
the renderer — pure, jitted, differentiable functions of pytree parameters."""
