"""The Foxglove layout of ``deploy/foxglove/nvbm-layout.json`` (``python -m nvbm.station.foxglove [PATH]``
writes it): the panels read only the station's channels (:mod:`nvbm.station.foxglove_schema`), so the
same layout shows the live view and the recording."""

from __future__ import annotations

from typing import Any

from .foxglove_schema import (ANNOTATIONS_TOPIC, CALIBRATION_TOPIC, CAMERA_FRAME, IMAGE_TOPIC, LINK_TOPIC, RATES_TOPIC,
                              ROOT_FRAME, SCENE_TOPIC, TF_TOPIC, error_topic, estimator_topic, uav_frame)

#: the frustum's depth drawn in the 3D panel, metres (also the scene's frustum lines)
FRUSTUM_DEPTH_M = 1.0


def layout_topics() -> set[str]:
    """The topics :func:`layout` reads."""
    return {TF_TOPIC, SCENE_TOPIC, CALIBRATION_TOPIC, IMAGE_TOPIC, ANNOTATIONS_TOPIC, RATES_TOPIC, LINK_TOPIC,
            estimator_topic("tdkf"), estimator_topic("smoother"), error_topic("tdkf"), error_topic("smoother")}


def layout() -> dict[str, Any]:
    """The Foxglove layout of ``deploy/foxglove/nvbm-layout.json`` (Foxglove's import format:
    ``configById``, ``layout``, ``globalVariables``, ``userNodes``): the 3D scene in L, the NVBM
    pixels, plots of the errors, latencies and rates, and the link state."""
    def plot(title: str, series: list[tuple[str, str]], ylabel: str) -> dict:
        return {"title": title, "paths": [{"value": v, "enabled": True, "timestampMethod": "receiveTime", "label": lab}
                                          for v, lab in series],
                "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
                "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp", "followingViewWidth": 30,
                "sidebarDimension": 240, "yAxisLabel": ylabel}

    frames = {uav_frame("tdkf"): {"visible": True}, uav_frame("smoother"): {"visible": True},
              uav_frame("truth"): {"visible": True}, CAMERA_FRAME: {"visible": True}, ROOT_FRAME: {"visible": True}}
    config = {
        "3D!nvbm": {"cameraState": {"distance": 14.0, "perspective": True, "phi": 55.0, "thetaOffset": 45.0,
                                    "target": [0, 0, 1.5], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                                    "fovy": 45, "near": 0.01, "far": 5000},
                    "followMode": "follow-none", "followTf": ROOT_FRAME,
                    "scene": {"transforms": {"showLabel": True, "axisScale": 1.0, "editable": False}},
                    "transforms": {f"frame:{k}": v for k, v in frames.items()},
                    "topics": {TF_TOPIC: {"visible": True}, SCENE_TOPIC: {"visible": True},
                               CALIBRATION_TOPIC: {"visible": True, "distance": FRUSTUM_DEPTH_M, "color": "#ffcc1a"}},
                    "layers": {"grid": {"visible": True, "frameId": ROOT_FRAME, "size": 20, "divisions": 20,
                                        "lineWidth": 1, "color": "#248eff80", "position": [0, 0, 0],
                                        "rotation": [0, 0, 0], "layerId": "foxglove.Grid", "order": 1}},
                    "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point",
                                "poseEstimateTopic": "/initialpose", "poseEstimateXDeviation": 0.5,
                                "poseEstimateYDeviation": 0.5, "poseEstimateThetaDeviation": 0.26179939},
                    "imageMode": {}},
        "Image!nvbm": {"cameraState": {"distance": 20, "perspective": True, "phi": 60, "target": [0, 0, 0],
                                       "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1], "thetaOffset": 45,
                                       "fovy": 45, "near": 0.5, "far": 5000},
                       "followMode": "follow-pose", "scene": {}, "transforms": {}, "topics": {}, "layers": {},
                       "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                                   "pointTopic": "/clicked_point", "poseEstimateTopic": "/initialpose",
                                   "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5,
                                   "poseEstimateThetaDeviation": 0.26179939},
                       "imageMode": {"imageTopic": IMAGE_TOPIC, "calibrationTopic": CALIBRATION_TOPIC,
                                     "annotations": {ANNOTATIONS_TOPIC: {"visible": True}}, "synchronize": False,
                                     "rotation": 0, "flipHorizontal": False, "flipVertical": False}},
        "Plot!errors": plot("position error vs truth (m)", [(f"{error_topic('tdkf')}.err_m", "filter (tdkf)"),
                                                            (f"{error_topic('smoother')}.err_m", "smoother")], "m"),
        "Plot!latency": plot("end-to-end latency (ms)", [(f"{estimator_topic('tdkf')}.latency_ms", "filter (tdkf)"),
                                                         (f"{estimator_topic('smoother')}.latency_ms", "smoother")], "ms"),
        "Plot!rates": plot("stream rates at the station (Hz)",
                           [(f"{RATES_TOPIC}.{k}", k) for k in ("imu", "nvbm", "tracks", "tdkf", "smoother", "truth")],
                           "Hz"),
        "StateTransitions!links": {"paths": [{"value": f"{LINK_TOPIC}.{role}", "timestampMethod": "receiveTime",
                                              "label": f"{role} nodes alive"} for role in ("play", "frontend", "backend")],
                                   "isSynced": True, "showPoints": True},
    }
    tree = {"first": {"first": "3D!nvbm", "second": "Image!nvbm", "direction": "column", "splitPercentage": 62},
            "second": {"first": {"first": "Plot!errors", "second": "Plot!latency", "direction": "column"},
                       "second": {"first": "Plot!rates", "second": "StateTransitions!links", "direction": "column",
                                  "splitPercentage": 60},
                       "direction": "column"},
            "direction": "row", "splitPercentage": 58}
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": tree}
