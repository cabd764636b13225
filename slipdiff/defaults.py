"""Names and defaults that the command line offers and the modules behind it implement: the object
categories, the mesh files' up axes and length units, the scene's cameras, the dataset's image formats, the rollout
backends and the solver's iteration cap.

They live here, in a module that imports nothing, so that `slipdiff --help` and a mistyped option come
back at once instead of after torch, trimesh and mujoco are loaded (seconds); each implementing module
takes its names from here.
"""

CATEGORIES = ("gear", "fastener", "bracket", "container")
UP_AXES = ("z", "y", "x", "-z", "-y", "-x")  # the axis that points up in a mesh file
METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # a mesh file's length units
CAMERAS = ("front", "wrist")  # the scene's cameras (`sim.scene`)
# How the camera streams are stored (`lerobot_io`): "video" (MP4 files per camera, lerobot's own
# encoder) or "png" (one image per frame)
IMAGE_FORMATS = ("video", "png")
BACKENDS = ("local", "ray")  # where the main job's rollouts run (`backends`)
# the solver's default iteration cap (`deform.SlippageSolver.solve`, with its tolerance `deform.TOL`)
ITERATIONS = 150
