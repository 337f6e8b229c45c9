"""How the files beside this script were written: by kapture 1.1.12 itself (``pip install kapture==1.1.12``),
so that nightday's kapture readers are tested on files the reference implementation wrote (its column
padding, its float formatting) and against poses it computed (``kapture.rigs_remove``).

Run from this folder: ``python make.py``. Not run by the tests (kapture is not a dependency of nightday).
"""

import json
import math
from pathlib import Path

import kapture
import numpy as np
from kapture.io.csv import global_features_to_file, kapture_to_dir, table_to_file
from kapture.io.features import get_global_features_fullpath, image_global_features_to_file

here = Path(__file__).resolve().parent
root = str(here / "map")
sensors = kapture.Sensors()
for cam in ("cam_a", "left", "right"):
    sensors[cam] = kapture.Camera(kapture.CameraType.SIMPLE_PINHOLE, [640, 480, 500, 320, 240])
records = kapture.RecordsCamera()
records[0, "cam_a"] = "map/a.jpg"
records[1, "left"] = "map/b_left.jpg"
records[1, "right"] = "map/b_right.jpg"
records[2, "left"] = "map/c.jpg"  # no pose at timestamp 2
c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)  # 45 degrees about y
rigs = kapture.Rigs()
rigs["rig", "left"] = kapture.PoseTransform(r=[1, 0, 0, 0], t=[0.3, 0, 0])
rigs["rig", "right"] = kapture.PoseTransform(r=[c, 0, s, 0], t=[-0.3, 0.1, 0])
trajectories = kapture.Trajectories()
trajectories[0, "cam_a"] = kapture.PoseTransform(r=[0.5, 0.5, 0.5, 0.5], t=[1.25, -2.0, 3.0])
trajectories[1, "rig"] = kapture.PoseTransform(r=[c, 0, 0, s], t=[0.0, 10.0, -1.5])
global_features = kapture.GlobalFeatures("densevlad", np.float32, 4, "L2")
for name in ("map/a.jpg", "map/b_left.jpg"):
    global_features.add(name)
kapture_to_dir(root, kapture.Kapture(sensors=sensors, records_camera=records, rigs=rigs,
                                     trajectories=trajectories))
global_features_to_file(str(here / "map" / "reconstruction" / "global_features" / "densevlad" /
                            "global_features.txt"), global_features)
vectors = {"map/a.jpg": [0.5, -0.5, 0.5, -0.5], "map/b_left.jpg": [1.0, 0.0, 0.0, 0.0]}
for name, vector in vectors.items():
    image_global_features_to_file(get_global_features_fullpath("densevlad", root, name),
                                  np.asarray(vector, np.float32))
with open(here / "pairs.txt", "w") as handle:
    table_to_file(handle, [("query/1.jpg", "map/a.jpg", 0.75), ("query/1.jpg", "map/b_left.jpg", 0.5)],
                  header="# query_image, map_image, score")

# the camera poses, as kapture itself resolves the rig
cameras = kapture.rigs_remove(trajectories, rigs)
expected = {}
for timestamp, device in cameras.key_pairs():
    name = records[timestamp].get(device)
    if name is not None:
        pose = cameras[timestamp, device]
        expected[name] = {"qvec": [float(v) for v in pose.r_raw], "tvec": [float(v) for v in pose.t_raw]}
(here / "expected.json").write_text(json.dumps({"poses": expected, "global_features": vectors}, sort_keys=True) + "\n")
