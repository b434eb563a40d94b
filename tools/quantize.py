#!/usr/bin/env python3
"""INT8 static QDQ quantisation of a float feature extractor, with ONNX Runtime's own tools.

    .venv/bin/python tools/quantize.py --model efficientnet_lite2_300 [--model-dir models]
        [--float-convs 5] [--no-reduce-range] [--check-deterministic]

Reads ``<model-dir>/<model>.json`` and its .onnx (written by tools/convert_model.py), and writes
``<model-dir>/<model>_int8.onnx`` and ``<model-dir>/<model>_int8.json``: a new model beside the
float one, same input contract (size, mean/std, RGB NCHW, outputs ``features`` and ``logits``).

Quantisation: ``onnxruntime.quantization.quant_pre_process`` (shape inference and ORT's graph
optimisation), then ``quantize_static`` in the QDQ format, weights int8 per output channel
(symmetric) in 7 bits (``reduce_range``), activations uint8 (asymmetric), MinMax calibration;
Conv, Add and Clip quantised, the global average pool and what follows it left in float, and the
first ``--float-convs`` convolutions (default 5: the stem and the first two blocks, at the highest
resolution) left in float too. Both choices are measured (docs/speed.md): x86 CPUs without VNNI
(AVX2, as this project's machines) multiply uint8 by int8 with pairs summed into saturating
16-bit lanes, and full 8-bit weights overflow there (features' cosine to the float model on the
calibration inputs, Lite0: 0.853 mean with 8-bit weights, 0.924 with 7); the first layers see
the raw image and are the most sensitive (0.924 -> 0.982 with the first five in float).

Calibration images are in no evaluation set: the colour and grey sample pictures bundled inside
the scikit-image wheel (``skimage.data``, no download), see ``CALIBRATION_IMAGES``, each seen as
fixed crops (the whole picture squashed to a square, the centre square and the four corner
squares of side 3/4 of the short side, and the mirror image of the centre square): 147 inputs.
Each crop is resized with Pillow's bicubic filter to the model's input and normalised like the
worker does, (x - mean) / std. Nothing is random: the same inputs, the same ONNX Runtime version
and the same float model give the same int8 bytes (checked by ``--check-deterministic``).
"""
import argparse
import hashlib
import json
import os
import sys
import tempfile

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process
from PIL import Image

# skimage.data pictures that ship inside the wheel (no pooch download), grey ones made RGB.
CALIBRATION_IMAGES = [
    "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
    "retina", "colorwheel", "logo", "camera", "coins", "moon", "clock", "grass", "gravel",
    "brick", "cell", "page", "text", "microaneurysms", "cat",
]


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def load_rgb(name):
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    if img.shape[2] == 4:  # logo: RGBA over white
        alpha = img[:, :, 3:4].astype(np.float32) / 255.0
        img = (img[:, :, :3].astype(np.float32) * alpha + 255.0 * (1.0 - alpha)).round()
    return np.ascontiguousarray(img.astype(np.uint8))


def crops(img):
    """The fixed crops of one picture: whole, centre, four corners, mirrored centre."""
    h, w = img.shape[:2]
    yield img
    s = min(h, w)
    cy, cx = (h - s) // 2, (w - s) // 2
    centre = img[cy:cy + s, cx:cx + s]
    yield centre
    c = (3 * s) // 4
    for y, x in ((0, 0), (0, w - c), (h - c, 0), (h - c, w - c)):
        yield img[y:y + c, x:x + c]
    yield centre[:, ::-1]


def tensor(rgb, spec):
    size = spec["input_size"]
    im = Image.fromarray(np.ascontiguousarray(rgb)).resize((size, size), Image.BICUBIC)
    x = np.asarray(im, dtype=np.float32)
    x = (x - np.asarray(spec["mean"], np.float32)) / np.asarray(spec["std"], np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def calibration_tensors(spec):
    return [tensor(c, spec) for name in CALIBRATION_IMAGES for c in crops(load_rgb(name))]


class Reader(CalibrationDataReader):
    def __init__(self, input_name, tensors):
        self.input_name = input_name
        self.it = iter(tensors)

    def get_next(self):
        x = next(self.it, None)
        return None if x is None else {self.input_name: x}


OP_TYPES = ["Conv", "Add", "Clip"]


def first_convs(path, n):
    """The names of the first ``n`` Conv nodes of the model at ``path``, in graph order."""
    import onnx

    convs = [node.name for node in onnx.load(path).graph.node if node.op_type == "Conv"]
    return convs[:n]


def quantize(src_onnx, dst_onnx, spec, tensors, float_convs, reduce_range):
    with tempfile.TemporaryDirectory() as tmp:
        pre = os.path.join(tmp, "pre.onnx")
        # The graph has static shapes but the batch: ONNX shape inference is enough (no sympy).
        quant_pre_process(src_onnx, pre, skip_symbolic_shape=True)
        quantize_static(
            pre,
            dst_onnx,
            Reader(spec["input_name"], tensors),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            reduce_range=reduce_range,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            # One ORT thread for the calibration runs: the ranges then do not depend on the
            # machine's core count.
            calibration_providers=["CPUExecutionProvider"],
            op_types_to_quantize=OP_TYPES,
            nodes_to_exclude=first_convs(pre, float_convs),
        )


def features(onnx_path, spec, tensors):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
    return np.concatenate(
        [sess.run([spec["output_name"]], {spec["input_name"]: x})[0] for x in tensors])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="efficientnet_lite2_300")
    ap.add_argument("--model-dir", default="models")
    ap.add_argument("--float-convs", type=int, default=5,
                    help="the first N convolutions stay in float (default 5)")
    ap.add_argument("--no-reduce-range", action="store_true",
                    help="full 8-bit weights (overflow on x86 CPUs without VNNI)")
    ap.add_argument("--check-deterministic", action="store_true",
                    help="quantise twice and fail unless both files are the same bytes")
    a = ap.parse_args()

    src_manifest = os.path.join(a.model_dir, a.model + ".json")
    spec = json.load(open(src_manifest))
    src_onnx = os.path.join(a.model_dir, spec["onnx"])
    if sha256(src_onnx) != spec["sha256"]:
        sys.exit(f"{src_onnx}: sha256 differs from {src_manifest}")
    out_id = a.model + "_int8"
    dst_onnx = os.path.join(a.model_dir, out_id + ".onnx")
    tensors = calibration_tensors(spec)

    tmp_onnx = dst_onnx + ".tmp"
    options = (a.float_convs, not a.no_reduce_range)
    quantize(src_onnx, tmp_onnx, spec, tensors, *options)
    if a.check_deterministic:
        again = dst_onnx + ".tmp2"
        quantize(src_onnx, again, spec, tensors, *options)
        same = sha256(again) == sha256(tmp_onnx)
        os.remove(again)
        if not same:
            os.remove(tmp_onnx)
            sys.exit("two quantisations of the same model gave different bytes")

    # How far the int8 features are from the float ones, on the calibration inputs.
    f = features(src_onnx, spec, tensors)
    q = features(tmp_onnx, spec, tensors)
    cos = (f * q).sum(1) / (np.linalg.norm(f, axis=1) * np.linalg.norm(q, axis=1))
    os.replace(tmp_onnx, dst_onnx)

    manifest = {k: spec[k] for k in ("input_name", "output_name", "input_size", "layout",
                                      "channel_order", "mean", "std", "feature_dim")}
    manifest = {
        "id": out_id,
        "onnx": out_id + ".onnx",
        "sha256": sha256(dst_onnx),
        **manifest,
        "source_model": spec["id"],
        "source_onnx_sha256": spec["sha256"],
        "converter": "tools/quantize.py",
        "quantization": {
            "format": "QDQ",
            "weights": "int8, per channel, symmetric" + (", 7-bit range" if options[1] else ""),
            "float_convs": options[0],
            "activations": "uint8, per tensor, asymmetric",
            "calibration": "MinMax",
            "calibration_images": "skimage.data: " + ", ".join(CALIBRATION_IMAGES),
            "calibration_inputs": len(tensors),
            "onnxruntime": ort.__version__,
        },
        "calibration_cosine_min": round(float(cos.min()), 6),
        "calibration_cosine_mean": round(float(cos.mean()), 6),
    }
    path = os.path.join(a.model_dir, out_id + ".json")
    with open(path + ".tmp", "w") as fh:
        fh.write(json.dumps(manifest, indent=2) + "\n")
    os.replace(path + ".tmp", path)
    print(f"{dst_onnx}: sha256 {manifest['sha256']}, {len(tensors)} calibration inputs, "
          f"cosine to float min {cos.min():.4f} mean {cos.mean():.4f}")


if __name__ == "__main__":
    main()
