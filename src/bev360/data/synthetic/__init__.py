"""Synthetic Dur360BEV: street scenes sampled per frame, ray-cast through the dual-fisheye camera, written in
the official on-disk layout (docs/reference.md#dataset-layout) so that every reader, check and model runs on
it unchanged.

One job per module: :mod:`.scene` (the scene model), :mod:`.sampling` (drawing scenes from a seed),
:mod:`.render` (the ray-cast renderer), :mod:`.lidar` (OS1-128 sweeps) and :mod:`.writer` (the layout on
disk, workers, resume). The package re-exports the names callers use, e.g. ``synthetic.generate(...)``.

What a generated root holds, and the choices behind it:

* ``image/data/*.png`` store the RAW camera arrangement (``upright_to_raw`` of the rendered upright frame,
  #image-re-arrangement), so the dataset's ``raw_to_upright`` is exercised exactly as on real data.
* ``labels/data/*.txt`` use the real ``class h w l x y z yaw`` lines (#label-files). ``z`` is the **box
  centre** (the reference leaves centre vs bottom unverified; the rasteriser ignores z either way). Vehicles
  are ``Car``/``Bus``/``Truck``; distractors are labelled ``Pedestrian``, ``Cyclist``, ``Pole`` and ``Tree``
  (only Pedestrian is a class the reference keeps). Buildings and hedges are left unlabelled, as a 3D box
  annotation tool would. The ego car (roof visible below the camera) is never labelled (#label-files).
* ``oxts/data/*.txt`` hold one line of 6 floats (#oxts-files) along a plausible drive near Durham.
* ``ouster_points/`` exists **only** with ``lidar=True``. Without LiDAR the whole modality folder is absent
  (no data, no ``timestamps.txt``, no ``dataformat.txt``), so the timestamp line counts of all *present*
  modalities agree and a camera-only set passes ``check_layout(require_lidar=False)``.
* ``metadata/dataset_indices.pkl`` holds one contiguous held-out block starting at 70 % of the frames, like
  the real split (11510/16407 ≈ 0.70, #split-pickle-and-sensor-metadata); ``metadata/os1.json`` and
  ``md5sums.txt`` complete it.

``render_equirect(scene)`` / ``equirect_frame(seed, index)`` ray-cast the same scenes as 2:1 equirectangular
panoramas (:mod:`bev360.geometry.equirect`), for ``predict input_format=equirect``; a generated root holds none.

Frames are independent given ``(seed, index)``: the per-frame generator is ``np.random.default_rng([seed,
index])``, so any number of workers writes the same bytes and an interrupted run resumes by rendering only
the frames whose files are missing. Files are written to a temporary name and renamed into place, so a
frame file that exists is complete.
"""

from __future__ import annotations

from bev360.data.synthetic.lidar import (
    LIDAR_MAX_RANGE_M,
    LIDAR_SCAN_NS,
    LIDAR_VFOV_DEG,
    lidar_rays,
    render_lidar,
)
from bev360.data.synthetic.render import EQUIRECT_SIZE, equirect_frame, render_equirect, render_frame
from bev360.data.synthetic.sampling import MAX_VEHICLE_RANGE_M, frame_scene, sample_scene
from bev360.data.synthetic.scene import Part, Road, Scene, SceneObject, make_vehicle
from bev360.data.synthetic.writer import (
    DEFAULT_FRAMES,
    DEFAULT_ROOT,
    VAL_START_FRACTION,
    ensure_default,
    generate,
    is_complete,
    read_back_upright,
)

__all__ = [
    "DEFAULT_ROOT",
    "DEFAULT_FRAMES",
    "VAL_START_FRACTION",
    "MAX_VEHICLE_RANGE_M",
    "LIDAR_MAX_RANGE_M",
    "LIDAR_VFOV_DEG",
    "LIDAR_SCAN_NS",
    "Part",
    "SceneObject",
    "Road",
    "Scene",
    "make_vehicle",
    "sample_scene",
    "frame_scene",
    "render_frame",
    "render_equirect",
    "equirect_frame",
    "EQUIRECT_SIZE",
    "render_lidar",
    "lidar_rays",
    "generate",
    "ensure_default",
    "is_complete",
    "read_back_upright",
]
