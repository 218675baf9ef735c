"""Sparse frames against whole frames: compression codecs, bytes on disk, and ``process``.

Prints, on frames of the synthetic rig (sensor noise, clutter, the packaged walk):

1. each codec the store could use on the chunks of runs a capture writes (zstd levels 1 and
   3, lz4, zlib level 1): compression ratio and microseconds per camera-frame to compress
   and decompress (the store uses zstd level 1: ``openmocap/cameras/sparse.py``);
2. bytes per camera-frame stored as PNG (levels 0 and 1) and as sparse frames, and what that
   is for 8 cameras at 100 Hz, MB/s;
3. ``process`` of one rendered take stored as PNG and as sparse frames, in this one run:
   wall time, camera-frames per second, the time spent reading frames, and the ratios.

Run: python benchmarks/bench_sparse.py [--cameras 8] [--frames 1000] [--floor 40]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zlib
from pathlib import Path

import lz4.frame
import zstandard

from openmocap.cameras.sparse import CHUNK_FRAMES, SparseFrame
from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.cli import main as cli
from openmocap.processing import process_take
from openmocap.take_command import convert_take


def codecs(frames: list[SparseFrame]) -> None:
    chunks = []
    for k in range(0, len(frames), CHUNK_FRAMES):
        part = frames[k:k + CHUNK_FRAMES]
        chunks.append(b"".join(f.runs.astype("<u2").tobytes() for f in part)
                      + b"".join(f.values.tobytes() for f in part))
    raw = sum(map(len, chunks))
    ways = {
        "zstd level 1": (zstandard.ZstdCompressor(level=1).compress,
                         zstandard.ZstdDecompressor().decompress),
        "zstd level 3": (zstandard.ZstdCompressor(level=3).compress,
                         zstandard.ZstdDecompressor().decompress),
        "lz4 frame": (lz4.frame.compress, lz4.frame.decompress),
        "zlib level 1": (lambda b: zlib.compress(b, 1), zlib.decompress),
    }
    print(f"1. codecs on {len(frames)} camera-frames of runs ({raw / len(frames):.0f} bytes "
          "each before compression):")
    for name, (pack, unpack) in ways.items():
        start = time.perf_counter()
        packed = [pack(c) for c in chunks]
        mid = time.perf_counter()
        for p in packed:
            unpack(p)
        end = time.perf_counter()
        print(f"   {name:13s} ratio {raw / sum(map(len, packed)):4.2f}  compress "
              f"{(mid - start) / len(frames) * 1e6:5.1f} us  decompress "
              f"{(end - mid) / len(frames) * 1e6:5.1f} us per camera-frame")


def process(take: Path, out: Path) -> tuple[float, float, float]:
    start = time.perf_counter()
    result = process_take(take, out)
    wall = time.perf_counter() - start
    return wall, result.camera_frames_per_second, result.decode_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--floor", type=int, default=40)
    args = parser.parse_args()

    cameras, _ = synthetic_rig_cameras(2, rate=100.0, realtime=False)
    cameras[0].open()
    sparse = [SparseFrame.from_image("cam0", i, 0.0, cameras[0].grab().image, args.floor)
              for i in range(500)]
    codecs(sparse)

    with tempfile.TemporaryDirectory(prefix="openmocap-bench-sparse-") as tmp:
        folder = Path(tmp)
        png = folder / "png"
        assert cli(["render", str(png), "--cameras", str(args.cameras), "--frames",
                    str(args.frames), "--quiet"]) == 0
        stored = folder / "sparse"
        convert_take(png, stored, "sparse", floor=args.floor)
        png0 = folder / "png0"
        convert_take(stored, png0, "png", png_compression=0)
        n = args.cameras * args.frames
        sizes = {"PNG level 1 (render)": sum(p.stat().st_size for p in png.rglob("*.png")),
                 "PNG level 0": sum(p.stat().st_size for p in png0.rglob("*.png")),
                 f"sparse, floor {args.floor}": sum(p.stat().st_size
                                                   for p in stored.glob("*.runs"))}
        print(f"2. bytes per camera-frame ({args.cameras} cameras, {args.frames} frames):")
        for name, size in sizes.items():
            print(f"   {name:22s} {size / n:9.0f} B  = {size / n * 800 / 1e6:7.2f} MB/s for "
                  "8 cameras at 100 Hz")
        print(f"3. process, {args.cameras} cameras x {args.frames} frames, the same frames "
              "stored two ways (one run):")
        figures = {name: process(take, folder / f"{name}.trc")
                   for name, take in (("png", png), ("sparse", stored))}
        for name, (wall, rate, decode) in figures.items():
            print(f"   {name:6s} {wall:6.1f} s wall, {rate:6.0f} camera-frames/s, "
                  f"{decode:6.1f} s reading frames (all cameras' threads)")
        (pw, pr, pd), (sw, sr, sd) = figures["png"], figures["sparse"]
        same = ((folder / "png.trc").read_bytes().split(b"\n", 1)[1]
                == (folder / "sparse.trc").read_bytes().split(b"\n", 1)[1])
        print(f"   sparse / png: {pw / sw:.1f}x faster in wall time, {sr / pr:.1f}x the "
              f"camera-frames per second, {pd / max(sd, 1e-9):.0f}x less time reading "
              f"frames; TRC byte-identical: {same}")


if __name__ == "__main__":
    main()
