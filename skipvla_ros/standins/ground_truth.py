"""The stand-in's ground truth on ``/sim/objects`` (evaluation only): SimObject <-> MarkerArray.

One CUBE marker per object in the base frame: ``ns`` = object name, ``text`` = kind, pose and scale from
the physics state, colour its rgba.
"""

from __future__ import annotations

import numpy as np
from visualization_msgs.msg import Marker, MarkerArray

from skipvla_ros.standins.yam_sim import SimObject


def objects_to_markers(objects: list[SimObject], stamp, frame_id: str) -> MarkerArray:
    markers = MarkerArray()
    for i, obj in enumerate(objects):
        m = Marker(type=Marker.CUBE, action=Marker.ADD, id=i, ns=obj.name, text=obj.kind)
        m.header.stamp = stamp
        m.header.frame_id = frame_id
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in obj.position)
        (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
         m.pose.orientation.w) = (float(v) for v in obj.quat_xyzw)
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in obj.size)
        m.color.r, m.color.g, m.color.b, m.color.a = (float(v) for v in obj.colour)
        markers.markers.append(m)
    return markers


def objects_from_markers(msg: MarkerArray) -> list[SimObject]:
    out = []
    for m in msg.markers:
        p, o, s, c = m.pose.position, m.pose.orientation, m.scale, m.color
        out.append(SimObject(name=m.ns, kind=m.text, colour=(c.r, c.g, c.b, c.a),
                             position=np.array([p.x, p.y, p.z]), quat_xyzw=np.array([o.x, o.y, o.z, o.w]),
                             size=np.array([s.x, s.y, s.z])))
    return out
