#!/usr/bin/env python3
"""Writes the golden CDR payloads and RIHS01 hashes the ros2 crate's tests compare against.

Independent of the crate: rosbags (pure Python, its own CDR serialiser and its own RIHS01
implementation, with the ROS 2 Jazzy message definitions). Run offline from this folder:

    python3 -m venv /tmp/rb && /tmp/rb/bin/pip install rosbags==0.11.9
    /tmp/rb/bin/python make_golden.py

Each `<name>.cdr` is one message's payload (encapsulation header included); `hashes.txt`
holds `<type> <RIHS01 hash>` lines. The values are the ones `tests/golden.rs` rebuilds.
"""

from pathlib import Path

from rosbags.typesys import Stores, get_typestore

ts = get_typestore(Stores.ROS2_JAZZY)
T = ts.types
here = Path(__file__).parent

Time = T['builtin_interfaces/msg/Time']
Header = T['std_msgs/msg/Header']
Point = T['geometry_msgs/msg/Point']
Quaternion = T['geometry_msgs/msg/Quaternion']
Pose = T['geometry_msgs/msg/Pose']
Vector3 = T['geometry_msgs/msg/Vector3']
Transform = T['geometry_msgs/msg/Transform']
TransformStamped = T['geometry_msgs/msg/TransformStamped']

import numpy as np


def header(sec, nanosec, frame):
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame)


def pose(x, y, z, qx, qy, qz, qw):
    return Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def tf(parent, child, x, y, qz, qw, sec):
    return TransformStamped(
        header=header(sec, 5, parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=x, y=y, z=0.0),
            rotation=Quaternion(x=0.0, y=0.0, z=qz, w=qw),
        ),
    )


messages = {
    'string': ('std_msgs/msg/String', T['std_msgs/msg/String'](data='hello')),
    'occupancy_grid': (
        'nav_msgs/msg/OccupancyGrid',
        T['nav_msgs/msg/OccupancyGrid'](
            header=header(1700000000, 123456789, 'map'),
            info=T['nav_msgs/msg/MapMetaData'](
                map_load_time=Time(sec=1699999999, nanosec=1),
                resolution=0.05,
                width=3,
                height=2,
                origin=pose(-10.0, -5.5, 0.0, 0.0, 0.0, 0.25881904510252074, 0.9659258262890683),
            ),
            data=np.array([-1, 0, 100, 50, -1, 0], dtype=np.int8),
        ),
    ),
    'tf_message': (
        'tf2_msgs/msg/TFMessage',
        T['tf2_msgs/msg/TFMessage'](
            transforms=[
                tf('map', 'odom', 1.5, -2.0, 0.0, 1.0, 42),
                tf('odom', 'base_link', 0.25, 0.125, 0.7071067811865476, 0.7071067811865476, 43),
            ]
        ),
    ),
    'pose_stamped': (
        'geometry_msgs/msg/PoseStamped',
        T['geometry_msgs/msg/PoseStamped'](
            header=header(7, 8, 'map'), pose=pose(1.0, 2.0, 0.0, 0.0, 0.0, 0.5, 0.8660254037844386)
        ),
    ),
    'pose_array': (
        'geometry_msgs/msg/PoseArray',
        T['geometry_msgs/msg/PoseArray'](
            header=header(9, 10, 'tb3_0/map'),
            poses=[pose(1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0), pose(-3.0, 4.5, 0.0, 0.0, 0.0, 1.0, 0.0)],
        ),
    ),
    'empty_tf_message': ('tf2_msgs/msg/TFMessage', T['tf2_msgs/msg/TFMessage'](transforms=[])),
}

for name, (typename, message) in messages.items():
    (here / f'{name}.cdr').write_bytes(bytes(ts.serialize_cdr(message, typename)))

types = sorted({t for t, _ in messages.values()} | {
    'builtin_interfaces/msg/Time', 'std_msgs/msg/Header', 'geometry_msgs/msg/Pose',
    'geometry_msgs/msg/TransformStamped', 'nav_msgs/msg/MapMetaData',
})
(here / 'hashes.txt').write_text(''.join(f'{t} {ts.hash_rihs01(t)}\n' for t in types))
