"""How light and camera rays go: the tank scene, the ray tracer, the exact stratified solver, the camera."""
