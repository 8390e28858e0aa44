"""The sensors' mounting from a tf tree (pure: no file access).

A ROS tf tree is a forest: every frame has at most one parent. The mounting
of a sensor in the body is the product of the rotations along the tree path
between the body frame and the sensor's frame, walked up to their common
ancestor and down again (tf2 does the same). The body frame's axes are FRD
or FLU (``BODY_AXES``); the estimator's body is always FRD
(docs/conventions.md, "Vehicle body, IMU and star-camera mount").
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from starfusion.errors import InputError
from starfusion.flightlog.types import BODY_AXES, FRD_R_FLU, BodyMounting, StaticTransform


def body_axes_for(frame: str) -> str:
    """The axes a body frame's name implies: FRD for starfusion's ``body`` and ``*_frd`` (PX4, MAVROS), else FLU (REP 103)."""
    name = frame.lower()
    return "frd" if name == "body" or name.endswith("frd") else "flu"


class TfTree:
    """Parent links of a set of transforms; ``parent_R_child`` along any path of them."""

    def __init__(self, transforms: Sequence[StaticTransform]):
        self.parent: dict[str, StaticTransform] = {}
        for tf in transforms:
            other = self.parent.get(tf.child)
            if other is not None and other.parent != tf.parent:
                raise InputError(f"frame {tf.child!r} has two parents ({other.parent} and {tf.parent}); "
                                 "a tf tree gives each frame one")
            self.parent[tf.child] = tf
        self.frames = set(self.parent) | {tf.parent for tf in self.parent.values()}

    def ancestors(self, frame: str) -> list[str]:
        """``frame``, its parent, ..., the root."""
        out = [frame]
        while out[-1] in self.parent:
            out.append(self.parent[out[-1]].parent)
            if len(out) > len(self.frames) + 1:
                raise InputError(f"the tf tree has a loop through {frame!r}")
        return out

    def root(self, frame: str) -> str:
        return self.ancestors(frame)[-1]

    def root_R(self, frame: str) -> np.ndarray:
        """root_R_frame: the frame's axes in its root's."""
        R = np.eye(3)
        for f in self.ancestors(frame)[:-1]:
            R = self.parent[f].parent_R_child @ R
        return R

    def path(self, a: str, b: str) -> tuple[str, ...]:
        """The frames from ``a`` to ``b`` through their common ancestor."""
        up_a, up_b = self.ancestors(a), self.ancestors(b)
        common = next((f for f in up_a if f in set(up_b)), None)
        if common is None:
            return ()
        down = up_b[:up_b.index(common)]
        return tuple(up_a[:up_a.index(common) + 1]) + tuple(reversed(down))

    def R(self, parent: str, child: str) -> np.ndarray:
        """parent_R_child; raises InputError when no chain of transforms joins them."""
        if parent == child:
            return np.eye(3)
        for f in (parent, child):
            if f not in self.frames:
                raise InputError(f"no transform names frame {f!r} (frames: {', '.join(sorted(self.frames)) or 'none'})")
        if self.root(parent) != self.root(child):
            raise InputError(f"no chain of transforms joins {parent!r} and {child!r} (their trees are rooted at "
                             f"{self.root(parent)!r} and {self.root(child)!r})")
        return self.root_R(parent).T @ self.root_R(child)


def body_mounting(transforms: Sequence[StaticTransform], imu_frame: str, camera_frame: str, *,
                  body_frame: str | None = None, body_axes: str = "auto") -> BodyMounting:
    """The IMU's and the camera's mounting in the estimator's FRD body.

    body_frame None: the root of the tree holding both sensors (a lone
    sensor frame with no transforms is its own body). body_axes "auto": from
    the body frame's name (``body_axes_for``); "frd" or "flu" to say so.
    Raises InputError naming what is missing and what to pass.
    """
    if body_axes != "auto" and body_axes not in BODY_AXES:
        raise InputError(f"body axes {body_axes!r}: pass auto, {' or '.join(BODY_AXES)}")
    tree = TfTree(transforms)
    if body_frame is None:
        roots = {tree.root(f) if f in tree.frames else f for f in (imu_frame, camera_frame)}
        if len(roots) > 1:
            raise InputError(f"the IMU's frame {imu_frame!r} and the camera's {camera_frame!r} are in separate tf trees "
                             f"(rooted at {', '.join(sorted(roots))}); the log needs transforms joining them")
        body_frame = roots.pop()
    axes = body_axes_for(body_frame) if body_axes == "auto" else body_axes
    frd_R_frame = FRD_R_FLU if axes == "flu" else np.eye(3)
    hint = f" (pass --body-frame, one of: {', '.join(sorted(tree.frames))})" if tree.frames else ""
    mounted = {}
    for what, frame in (("IMU", imu_frame), ("camera", camera_frame)):
        try:
            mounted[what] = frd_R_frame @ tree.R(body_frame, frame), (tree.path(body_frame, frame) if frame != body_frame
                                                                       else (body_frame,))
        except InputError as exc:
            raise InputError(f"the {what}'s mounting: {exc}{hint}") from None
    return BodyMounting(body_frame, axes, mounted["IMU"][0], mounted["camera"][0], mounted["IMU"][1], mounted["camera"][1])
