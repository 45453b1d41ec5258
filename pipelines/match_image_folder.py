"""Match every pair of images in a folder into hloc-format HDF5 files (the first stage of an hloc mapping
pipeline), then print per-image keypoint counts and per-pair match counts read back from the files.

    python pipelines/match_image_folder.py --images IMG_DIR --outputs OUT_DIR [--conf vmatcher-t] [--window N]

``--window N`` pairs each image with the next N (video order) instead of all pairs. The HDF5 files are
exactly hloc's (features ``feats_<output>.h5``, matches ``<output>_pairs.h5``), ready for hloc's
triangulation / reconstruction or for ``vmatcher_hloc`` later stages.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py

from vmatcher_hloc import matching, pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=Path, required=True)
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--conf", default="vmatcher-t", choices=sorted(matching.confs))
    parser.add_argument("--window", type=int, default=None, help="sequential pairs instead of exhaustive")
    args = parser.parse_args()

    args.outputs.mkdir(parents=True, exist_ok=True)
    pairs_path = args.outputs / "pairs.txt"
    names = pairs.list_images(args.images)
    if args.window:
        pairs.pairs_from_sequential(pairs_path, image_list=names, window=args.window)
    else:
        pairs.pairs_from_exhaustive(pairs_path, image_list=names)
    features, matches = matching.main(matching.confs[args.conf], pairs_path, args.images, args.outputs)

    with h5py.File(features, "r") as f:
        for name in names:
            print(f"{name}: {len(f[name]['keypoints'])} keypoints")
    for name0, name1 in pairs.parse_pairs(pairs_path):
        print(f"{name0} - {name1}: {len(matching.get_matches(matches, name0, name1)[0])} matches")
    print(f"features: {features}\nmatches:  {matches}")


if __name__ == "__main__":
    main()
