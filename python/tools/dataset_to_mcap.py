#!/usr/bin/env python3
"""Writes a `nexo synth` dataset folder as a ROS 2 recording with Foxglove's own Python
writer (`mcap-ros2-support`): an independent writer for nexo's recording tests.

Only the standard library and mcap-ros2-support are needed (no numpy): PNGs go out as
CompressedImage bytes as they are, or are decoded here (zlib + PNG filters) for rgb8/bgr8
Image topics.

Layout differs from `nexo synth --format mcap` on purpose, as another vehicle's logger
would: camera frames hang off a `sensor_mount` link (two-link tf chains), the LiDAR sits
in its own frame yawed 90 degrees, camera stamps come 7 ms apart, CameraInfo is published
once (latched), the ground truth goes on `/<ns>/depth/ground_truth`.

    python3 dataset_to_mcap.py DATASET OUT.mcap [--images png|rgb8|bgr8] [--bad CASE]

`--bad` writes a broken recording for the error tests: `k-zero` (CameraInfo K all zero),
`short-step` (PointCloud2 point_step shorter than its fields), `tf-loop`, `tf-missing`,
`encoding` (the image topic's message encoding is `json`), `info-change` (the first
camera's CameraInfo published again with another focal length).
"""

import argparse
import json
import math
import struct
import tomllib
import zlib
from pathlib import Path

from mcap_ros2.writer import Writer

HEADER = """MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
SEP = "=" * 80 + "\n"
DEFS = {
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\n"
    "string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n" + SEP + HEADER,
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n"
    + SEP + HEADER,
    "sensor_msgs/msg/CameraInfo": "std_msgs/Header header\nuint32 height\nuint32 width\n"
    "string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n"
    "uint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n" + SEP + HEADER + SEP
    + "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
    "uint32 width\nbool do_rectify\n",
    "sensor_msgs/msg/PointCloud2": "std_msgs/Header header\nuint32 height\nuint32 width\n"
    "PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\n"
    "uint8[] data\nbool is_dense\n" + SEP + HEADER + SEP
    + "MSG: sensor_msgs/PointField\nuint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\n"
    "uint8 UINT16 = 4\nuint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\n"
    "uint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n" + SEP
    + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    "Transform transform\n" + SEP + HEADER + SEP
    + "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n" + SEP
    + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n" + SEP
    + "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
}
EPOCH_NS = 1_780_000_000_000_000_000
MOUNT = (0.3, 0.0, 0.2)  # base_link -> sensor_mount


def read_npy_f32(path):
    """(shape, raw little-endian float32 bytes) of a C-order float32 .npy."""
    b = Path(path).read_bytes()
    assert b[:6] == b"\x93NUMPY", path
    major = b[6]
    hlen = struct.unpack("<H", b[8:10])[0] if major == 1 else struct.unpack("<I", b[8:12])[0]
    start = (10 if major == 1 else 12) + hlen
    header = b[(10 if major == 1 else 12):start].decode("latin1")
    assert "'<f4'" in header and "'fortran_order': False" in header, header
    shape = tuple(int(x) for x in header.split("'shape': (")[1].split(")")[0].split(",") if x.strip())
    return shape, b[start:]


def png_rgb(path):
    """Decodes an 8-bit RGB, non-interlaced PNG with the standard library."""
    b = Path(path).read_bytes()
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(b):
        n = struct.unpack(">I", b[pos:pos + 4])[0]
        kind, body = b[pos + 4:pos + 8], b[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert depth == 8 and color == 2 and interlace == 0, "8-bit RGB PNG expected"
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = zlib.decompress(idat)
    stride = w * 3
    out = bytearray(h * stride)
    prev = bytearray(stride)
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for x in range(stride):
            a = line[x - 3] if x >= 3 else 0
            c = prev[x - 3] if x >= 3 else 0
            up = prev[x]
            if f == 1:
                line[x] = (line[x] + a) & 255
            elif f == 2:
                line[x] = (line[x] + up) & 255
            elif f == 3:
                line[x] = (line[x] + (a + up) // 2) & 255
            elif f == 4:
                p = a + up - c
                pa, pb, pc = abs(p - a), abs(p - up), abs(p - c)
                pr = a if pa <= pb and pa <= pc else (up if pb <= pc else c)
                line[x] = (line[x] + pr) & 255
        out[y * stride:(y + 1) * stride] = line
        prev = line
    return w, h, bytes(out)


def stamp(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def tf(parent, child, t, q_wxyz, ns):
    return {"header": {"stamp": stamp(ns), "frame_id": parent}, "child_frame_id": child,
            "transform": {"translation": {"x": t[0], "y": t[1], "z": t[2]},
                          "rotation": {"x": q_wxyz[1], "y": q_wxyz[2], "z": q_wxyz[3],
                                       "w": q_wxyz[0]}}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--images", default="png", choices=["png", "rgb8", "bgr8"])
    ap.add_argument("--bad", choices=["k-zero", "short-step", "tf-loop", "tf-missing", "encoding",
                                      "info-change"])
    a = ap.parse_args()
    root = Path(a.dataset)
    manifest = json.loads((root / "manifest.json").read_text())
    rig = tomllib.loads((root / "rig.toml").read_text())["camera"]
    with open(a.out, "wb") as f:
        w = Writer(f)
        s = {k: w.register_msgdef(k, v) for k, v in DEFS.items()}
        t0 = EPOCH_NS
        # Static transforms: base_link -> sensor_mount -> <cam>_optical; lidar yawed 90°.
        yaw = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
        links = [tf("base_link", "sensor_mount", MOUNT, (1.0, 0, 0, 0), t0),
                 tf("base_link", "velodyne", (0.94, 0.0, 1.84), yaw, t0)]
        for cam in rig:
            name = cam["name"].lower()
            tr = [cam["translation"][i] - MOUNT[i] for i in range(3)]
            links.append(tf("sensor_mount", f"{name}_optical", tr, tuple(cam["rotation"]), t0))
        if a.bad == "tf-loop":
            links.append(tf("cam_front_optical", "base_link", (0, 0, 0), (1.0, 0, 0, 0), t0))
        if a.bad == "tf-missing":
            links = [l for l in links if l["child_frame_id"] != "sensor_mount"]
        w.write_message("/tf_static", s["tf2_msgs/msg/TFMessage"], {"transforms": links}, t0, t0)
        for fi, fr in enumerate(manifest["frame_list"]):
            t = t0 + fr["timestamp_us"] * 1000
            d = root / fr["dir"]
            shape, pts = read_npy_f32(d / "lidar.npy")
            n = shape[0]
            # Ego -> velodyne frame (inverse of the 90° yaw and the mount).
            vals = struct.unpack(f"<{n * 5}f", pts)
            out = bytearray()
            for i in range(n):
                x, y, z, inten, ring = vals[i * 5:i * 5 + 5]
                x, y, z = x - 0.94, y, z - 1.84
                out += struct.pack("<fffff", y, -x, z, inten, ring)
            step = 20 if a.bad != "short-step" else 12
            fields = [{"name": nm, "offset": 4 * k, "datatype": 7, "count": 1}
                      for k, nm in enumerate(["x", "y", "z", "intensity", "ring"])]
            cloud = {"header": {"stamp": stamp(t), "frame_id": "velodyne"}, "height": 1,
                     "width": n, "fields": fields, "is_bigendian": False, "point_step": step,
                     "row_step": step * n, "data": bytes(out[:step * n]) if step == 20 else bytes(step * n),
                     "is_dense": True}
            w.write_message("/velodyne_points", s["sensor_msgs/msg/PointCloud2"], cloud, t, t)
            for ci, cam in enumerate(rig):
                name = cam["name"].lower()
                ts = t + 7_000_000 * ci
                hdr = {"stamp": stamp(ts), "frame_id": f"{name}_optical"}
                changed = a.bad == "info-change" and fi == 1 and ci == 0
                if fi == 0 or changed:
                    fx = cam["fx"] * (1.1 if changed else 1.0)
                    k = [fx, 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0]
                    if a.bad == "k-zero" and ci == 0:
                        k = [0.0] * 9
                    info = {"header": hdr, "height": cam["height"], "width": cam["width"],
                            "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k,
                            "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                            "p": [cam["fx"], 0.0, cam["cx"], 0.0, 0.0, cam["fy"], cam["cy"], 0.0,
                                  0.0, 0.0, 1.0, 0.0],
                            "binning_x": 0, "binning_y": 0,
                            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                    "do_rectify": False}}
                    w.write_message(f"/{name}/camera_info", s["sensor_msgs/msg/CameraInfo"],
                                    info, ts, ts)
                png = d / f"{cam['name']}.png"
                if a.images == "png":
                    msg = {"header": hdr, "format": "png", "data": png.read_bytes()}
                    topic, schema = f"/{name}/image/compressed", "sensor_msgs/msg/CompressedImage"
                else:
                    iw, ih, px = png_rgb(png)
                    if a.images == "bgr8":
                        b = bytearray(px)
                        b[0::3], b[2::3] = px[2::3], px[0::3]
                        px = bytes(b)
                    msg = {"header": hdr, "height": ih, "width": iw, "encoding": a.images,
                           "is_bigendian": 0, "step": iw * 3, "data": px}
                    topic, schema = f"/{name}/image_raw", "sensor_msgs/msg/Image"
                if a.bad == "encoding" and ci == 0:
                    continue
                w.write_message(topic, s[schema], msg, ts + 3_000_000, ts)
                (gh, gw), gt = read_npy_f32(d / f"{cam['name']}.depth.npy")
                w.write_message(f"/{name}/depth/ground_truth", s["sensor_msgs/msg/Image"],
                                {"header": hdr, "height": gh, "width": gw, "encoding": "32FC1",
                                 "is_bigendian": 0, "step": gw * 4, "data": gt},
                                ts + 3_000_000, ts)
        if a.bad == "encoding":
            # The first camera's images as JSON on a channel of their own schema.
            sid = w._writer.register_schema("sensor_msgs/msg/CompressedImage", "ros2msg",
                                            DEFS["sensor_msgs/msg/CompressedImage"].encode())
            cid = w._writer.register_channel(f"/{rig[0]['name'].lower()}/image/compressed",
                                             "json", sid)
            w._writer.add_message(cid, t0, b'{"format": "png"}', t0)
        w.finish()


if __name__ == "__main__":
    main()
