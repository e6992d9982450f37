#!/usr/bin/env python3
"""Writes a `nexo synth` dataset folder as a rosbag2 bag (MCAP storage, bag format 9) with
`rosbags` — a reimplementation of rosbag2's writer with the ROS 2 Humble message
definitions and its own CDR serializer: the recording a standard ROS 2 logger leaves
(`metadata.yaml` and `<name>_0.mcap` in a folder), for nexo's recording tests.

    python3 dataset_to_rosbag2.py DATASET OUT_DIR

Topics: `/tf_static` (base_link -> <cam>_optical_frame, base_link -> lidar), per camera
`/<cam>/image_raw` (rgb8), `/<cam>/camera_info` (every frame) and
`/<cam>/depth/ground_truth` (32FC1), and `/lidar/points` (PointCloud2 in the lidar frame,
x y z intensity, 16-byte points).
"""

import json
import struct
import sys
import tomllib
import zlib
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

EPOCH_NS = 1_790_000_000_000_000_000


def npy(path):
    b = Path(path).read_bytes()
    major = b[6]
    start = (10 if major == 1 else 12) + (
        struct.unpack("<H", b[8:10])[0] if major == 1 else struct.unpack("<I", b[8:12])[0])
    header = b[(10 if major == 1 else 12):start].decode("latin1")
    shape = tuple(int(x) for x in header.split("'shape': (")[1].split(")")[0].split(",") if x.strip())
    return np.frombuffer(b[start:], dtype="<f4").reshape(shape)


def png_rgb(path):
    """8-bit RGB PNG → uint8 [H, W, 3] (zlib + the five PNG filters, numpy per row)."""
    b = Path(path).read_bytes()
    pos, idat = 8, b""
    while pos < len(b):
        n = struct.unpack(">I", b[pos:pos + 4])[0]
        kind, body = b[pos + 4:pos + 8], b[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert depth == 8 and color == 2 and interlace == 0
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, w * 3 + 1)
    out = np.zeros((h, w * 3), dtype=np.int32)
    prev = np.zeros(w * 3, dtype=np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 255
        else:
            cur = np.zeros_like(line)
            for x in range(w * 3):
                a = cur[x - 3] if x >= 3 else 0
                c = prev[x - 3] if x >= 3 else 0
                if f == 1:
                    cur[x] = (line[x] + a) & 255
                elif f == 3:
                    cur[x] = (line[x] + (a + prev[x]) // 2) & 255
                else:
                    p = a + prev[x] - c
                    pa, pb, pc = abs(p - a), abs(p - prev[x]), abs(p - c)
                    pr = a if pa <= pb and pa <= pc else (prev[x] if pb <= pc else c)
                    cur[x] = (line[x] + pr) & 255
        out[y] = cur
        prev = cur
    return out.astype(np.uint8).reshape(h, w, 3)


def main():
    root, out = Path(sys.argv[1]), Path(sys.argv[2])
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    manifest = json.loads((root / "manifest.json").read_text())
    rig = tomllib.loads((root / "rig.toml").read_text())["camera"]

    def stamp(ns):
        return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)

    def header(ns, frame):
        return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)

    def tf(parent, child, t, q_wxyz):
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(EPOCH_NS, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](
                    x=q_wxyz[1], y=q_wxyz[2], z=q_wxyz[3], w=q_wxyz[0])))

    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        def conn(topic, msgtype):
            return w.add_connection(topic, msgtype, typestore=ts)

        c_tf = conn("/tf_static", "tf2_msgs/msg/TFMessage")
        c_lidar = conn("/lidar/points", "sensor_msgs/msg/PointCloud2")
        cams = []
        for cam in rig:
            n = cam["name"].lower()
            cams.append((conn(f"/{n}/image_raw", "sensor_msgs/msg/Image"),
                         conn(f"/{n}/camera_info", "sensor_msgs/msg/CameraInfo"),
                         conn(f"/{n}/depth/ground_truth", "sensor_msgs/msg/Image")))
        links = [tf("base_link", "lidar", (0.94, 0.0, 1.84), (1.0, 0, 0, 0))]
        links += [tf("base_link", f"{c['name'].lower()}_optical_frame", c["translation"],
                     c["rotation"]) for c in rig]
        w.write(c_tf, EPOCH_NS, ts.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=links),
                                                 "tf2_msgs/msg/TFMessage"))
        PF = T["sensor_msgs/msg/PointField"]
        for fr in manifest["frame_list"]:
            t = EPOCH_NS + fr["timestamp_us"] * 1000
            d = root / fr["dir"]
            pts = npy(d / "lidar.npy")
            xyzi = np.ascontiguousarray(pts[:, :4] - np.array([0.94, 0.0, 1.84, 0.0], dtype="<f4"))
            fields = [PF(name=nm, offset=4 * k, datatype=7, count=1)
                      for k, nm in enumerate(["x", "y", "z", "intensity"])]
            cloud = T["sensor_msgs/msg/PointCloud2"](
                header=header(t, "lidar"), height=1, width=len(xyzi), fields=fields,
                is_bigendian=False, point_step=16, row_step=16 * len(xyzi),
                data=np.frombuffer(xyzi.tobytes(), dtype=np.uint8), is_dense=True)
            w.write(c_lidar, t, ts.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
            for (c_img, c_info, c_gt), cam in zip(cams, rig):
                hd = header(t + 4_000_000, f"{cam['name'].lower()}_optical_frame")
                img = png_rgb(d / f"{cam['name']}.png")
                hh, ww = img.shape[:2]
                msg = T["sensor_msgs/msg/Image"](
                    header=hd, height=hh, width=ww, encoding="rgb8", is_bigendian=0,
                    step=ww * 3, data=img.reshape(-1))
                w.write(c_img, t + 6_000_000, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
                fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
                info = T["sensor_msgs/msg/CameraInfo"](
                    header=hd, height=hh, width=ww, distortion_model="plumb_bob",
                    d=np.zeros(5), k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
                    r=np.eye(3).reshape(-1),
                    p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]),
                    binning_x=0, binning_y=0,
                    roi=T["sensor_msgs/msg/RegionOfInterest"](
                        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                w.write(c_info, t + 6_000_000, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
                gt = npy(d / f"{cam['name']}.depth.npy")
                gmsg = T["sensor_msgs/msg/Image"](
                    header=hd, height=hh, width=ww, encoding="32FC1", is_bigendian=0,
                    step=ww * 4, data=np.frombuffer(gt.astype("<f4").tobytes(), dtype=np.uint8))
                w.write(c_gt, t + 6_000_000, ts.serialize_cdr(gmsg, "sensor_msgs/msg/Image"))


if __name__ == "__main__":
    main()
