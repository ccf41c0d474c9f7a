"""Convert masks from Grounded-SAM, Mask R-CNN / Detectron2 exports or COCO JSON into the
`precomputed` format (README "Importing masks from other tools").

  python experiments/import_masks.py --format grounded_sam --in gsam_out/ --out masks/ \
      --classes configs/sevenscenes.py
  python experiments/import_masks.py --format coco --in preds.json --out masks/ \
      --classes "chair,table,wall|wall|stuff" --size 640x480 --strict

then run with --config.perception.masks.backend=precomputed
--config.perception.precomputed.path=masks/
"""

import argparse
import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from panrecon_jax.config import load_config  # noqa: E402
from panrecon_jax.data.classes import ClassRegistry  # noqa: E402
from panrecon_jax.perception.importers import FORMATS, import_masks  # noqa: E402


def parse_classes(value: str) -> ClassRegistry:
    """The prompt list of a config file (configs/x.py[:arg]) or of a class list.

    A list is comma-separated (semicolons if any item holds a comma); each item is a class
    spec 'name|prompt words|thing or stuff' or a bare name (a thing class of that name).
    """
    if value.partition(":")[0].endswith(".py"):
        return ClassRegistry.from_specs(load_config(value).data.classes)
    items = [v.strip() for v in value.split(";" if ";" in value else ",") if v.strip()]
    return ClassRegistry.from_specs([v if "|" in v else f"{v}|{v}|thing" for v in items])


def parse_size(value: str):
    """(H, W) of 'WxH', or None for ''."""
    if not value:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {value!r}: expected WxH, e.g. 640x480") from None
    return h, w


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--in", dest="src", required=True,
                    help="input folder (grounded_sam, instance_pngs), .csv (instance_pngs) or "
                         ".json (coco)")
    ap.add_argument("--out", required=True, help="output folder (precomputed format)")
    ap.add_argument("--classes", required=True,
                    help="config file (configs/x.py[:arg]) whose data.classes is the prompt "
                         "list, or a class list 'chair,table,wall|wall|stuff'")
    ap.add_argument("--size", type=parse_size, default=None,
                    help="WxH to resize the id maps to (the scene's depth resolution)")
    ap.add_argument("--strict", action="store_true",
                    help="fail (write nothing) when a label is not in the prompt list")
    args = ap.parse_args(argv)
    registry = parse_classes(args.classes)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = import_masks(args.format, args.src, args.out, registry, strict=args.strict,
                               size_hw=args.size)
    for w in caught:
        if issubclass(w.category, UserWarning) and not issubclass(w.category, DeprecationWarning):
            print(f"warning: {w.message}", file=sys.stderr)
    print(summary.text())
    print(f"wrote {args.out} (summary in import_summary.json)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
