"""The vocabulary: the names and fixed quantities that the world, the data, the model, the
metrics and the server all speak. Each is defined here once.

Conventions: the ego frame is x forward, y left, z up, metres, yaw counter-clockwise from x.
"""

from __future__ import annotations

# The six cameras, in the order the model stacks them (nuScenes' names).
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")

# nuScenes' ten detection classes (the devkit's names), and the map's three (VAD's, MapTR's).
DETECTION_CLASSES = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)  # fmt: skip
VEHICLE_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle")
MAP_CLASSES = ("divider", "ped_crossing", "boundary")

# Driving commands, in VAD's order: 0 = turn right, 1 = turn left, 2 = go straight.
COMMANDS = ("right", "left", "straight")

# The CAN bus vector, in this order (ego frame, SI units: m/s, m/s^2, rad/s, rad).
CAN_BUS_FIELDS = ("speed", "velocity_x", "velocity_y", "accel_x", "accel_y", "yaw_rate", "steering")

# Time: keyframes, plan waypoints and forecast steps are 0.5 s apart (2 Hz, as nuScenes).
PLAN_STEP_S = 0.5
PLAN_STEPS = 6  # the plan's waypoints: 3 s
MOTION_STEPS = 12  # the forecast's steps: 6 s

# Geometry (ego frame, metres): (x_min, x_max, y_min, y_max).
DETECTION_RANGE = (-51.2, 51.2, -51.2, 51.2)
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)  # the paper's 60 m x 30 m perception range
MAP_POINTS = 20  # points per map polyline (MapTR's, VAD's)

# The ego vehicle (width, length, height), the same in the world, the metrics and the closed loop;
# nuScenes' is about 1.85 x 4.08.
EGO_SIZE_WLH = (1.9, 4.8, 1.6)
