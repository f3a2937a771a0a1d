"""The Foxglove channels of the station's view: topic names, frames and JSON schemas.

The schemas carry Foxglove's well-known field names (``foxglove.FrameTransform``, ``SceneUpdate``,
``CameraCalibration``, ``CompressedImage``, ``ImageAnnotations``) and the station's own series
(``nvbm.*``); the live server and the MCAP use the same ones (:mod:`nvbm.station.foxglove`).
"""

from __future__ import annotations

TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
CALIBRATION_TOPIC = "/camera/calibration"
IMAGE_TOPIC = "/camera/image"
ANNOTATIONS_TOPIC = "/camera/nvbm"
RATES_TOPIC = "/nvbm/rates"
LINK_TOPIC = "/nvbm/link_state"
ROOT_FRAME = "L"
CAMERA_FRAME = "camera"
#: the streams of ``/nvbm/rates`` (a field each, 0 until it arrives) and the roles of ``/nvbm/link_state``
RATE_STREAMS = ("imu", "nvbm", "tracks", "tdkf", "smoother", "truth", "status", "calibration")
LINK_ROLES = ("play", "frontend", "backend", "rover_play")


def estimator_topic(source: str) -> str:
    return f"/nvbm/estimator/{source}"


def error_topic(source: str) -> str:
    return f"/nvbm/error/{source}"


def uav_frame(source: str) -> str:
    return f"uav_{source}"


# ---------------------------------------------------------------- JSON schemas (Foxglove's field names)
def _num() -> dict:
    return {"type": "number"}


def _int() -> dict:
    return {"type": "integer"}


def _obj(props: dict, title: str | None = None, optional: tuple[str, ...] = ()) -> dict:
    s = {"type": "object", "properties": props, "required": [k for k in props if k not in optional]}
    if title:
        s["title"] = title
    return s


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


def _nullable_num() -> dict:
    return {"anyOf": [{"type": "number"}, {"type": "null"}]}


_TIME = _obj({"sec": _int(), "nsec": _int()}, "time")
_VEC3 = _obj({k: _num() for k in "xyz"}, "foxglove.Vector3")
_QUAT = _obj({k: _num() for k in "xyzw"}, "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")
_COLOR = _obj({k: _num() for k in "rgba"}, "foxglove.Color")
_POINT2 = _obj({"x": _num(), "y": _num()}, "foxglove.Point2")
_POINT3 = _obj({k: _num() for k in "xyz"}, "foxglove.Point3")
_KV = _obj({"key": {"type": "string"}, "value": {"type": "string"}}, "foxglove.KeyValuePair")

FRAME_TRANSFORM = _obj({"timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                        "translation": _VEC3, "rotation": _QUAT}, "foxglove.FrameTransform")
_SPHERE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR}, "foxglove.SpherePrimitive")
_LINE = _obj({"type": {"type": "integer", "enum": [0, 1, 2]}, "pose": _POSE, "thickness": _num(),
              "scale_invariant": {"type": "boolean"}, "points": _arr(_POINT3), "color": _COLOR, "colors": _arr(_COLOR),
              "indices": _arr(_int())}, "foxglove.LinePrimitive")
_TEXT3 = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _num(), "scale_invariant": {"type": "boolean"},
               "color": _COLOR, "text": {"type": "string"}}, "foxglove.TextPrimitive")
_ENTITY = _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
                "frame_locked": {"type": "boolean"}, "metadata": _arr(_KV), "arrows": _arr({}), "cubes": _arr({}),
                "spheres": _arr(_SPHERE), "cylinders": _arr({}), "lines": _arr(_LINE), "triangles": _arr({}),
                "texts": _arr(_TEXT3), "models": _arr({})}, "foxglove.SceneEntity")
SCENE_UPDATE = _obj({"deletions": _arr({}), "entities": _arr(_ENTITY)}, "foxglove.SceneUpdate")
CAMERA_CALIBRATION = _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "width": _int(), "height": _int(),
                           "distortion_model": {"type": "string"}, "D": _arr(_num()),
                           "K": {**_arr(_num()), "minItems": 9, "maxItems": 9},
                           "R": {**_arr(_num()), "minItems": 9, "maxItems": 9},
                           "P": {**_arr(_num()), "minItems": 12, "maxItems": 12}}, "foxglove.CameraCalibration")
COMPRESSED_IMAGE = _obj({"timestamp": _TIME, "frame_id": {"type": "string"},
                         "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}},
                        "foxglove.CompressedImage")
_CIRCLE = _obj({"timestamp": _TIME, "position": _POINT2, "diameter": _num(), "thickness": _num(), "fill_color": _COLOR,
                "outline_color": _COLOR}, "foxglove.CircleAnnotation")
_POINTS = _obj({"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1, 2, 3, 4]}, "points": _arr(_POINT2),
                "outline_color": _COLOR, "outline_colors": _arr(_COLOR), "fill_color": _COLOR, "thickness": _num()},
               "foxglove.PointsAnnotation")
_TEXT2 = _obj({"timestamp": _TIME, "position": _POINT2, "text": {"type": "string"}, "font_size": _num(),
               "text_color": _COLOR, "background_color": _COLOR}, "foxglove.TextAnnotation")
IMAGE_ANNOTATIONS = _obj({"circles": _arr(_CIRCLE), "points": _arr(_POINTS), "texts": _arr(_TEXT2)},
                         "foxglove.ImageAnnotations")
ESTIMATOR_SAMPLE = _obj({"t_s": _num(), "latency_ms": _num(), "to_publish_ms": _num(), "compute_ms": _num(),
                         "n_landmarks": _int(), "status": _int()}, "nvbm.EstimatorSample")
POSITION_ERROR = _obj({"t_s": _num(), "err_m": _num(), "dx_m": _num(), "dy_m": _num(), "dz_m": _num()},
                      "nvbm.PositionError")
STATION_RATES = _obj({k: _num() for k in RATE_STREAMS}, "nvbm.StationRates")
LINK_STATE = _obj({**{k: _int() for k in LINK_ROLES},
                   "nodes": _arr(_obj({"role": {"type": "string"}, "name": {"type": "string"},
                                       "alive": {"type": "boolean"}}))}, "nvbm.LinkState")
