"""A custom YAML config: load it, override a field, see what differs from the defaults, run.

    python examples/03_custom_config.py --images my_photos/ --out out/
    # the same from the shell:
    patchrecon run my_photos/ out/ --config examples/03_custom_config.yaml --set fusion.conf_threshold=0.6
"""

from __future__ import annotations

import argparse
from pathlib import Path

from patchrecon.config import PipelineConfig, dump_yaml, load_yaml, replace_path, to_dict
from patchrecon.pipeline import RunOptions, run

HERE = Path(__file__).resolve().parent


def differences(conf: PipelineConfig, base: PipelineConfig) -> list[str]:
    """'section.field: default → value' for every field that differs."""
    a, b = to_dict(conf), to_dict(base)
    return [f"{s}.{k}: {b[s][k]} → {v}" for s in a if isinstance(a[s], dict)
            for k, v in a[s].items() if b[s].get(k) != v]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=HERE / "03_custom_config.yaml")
    ap.add_argument("--images", type=Path, help="photos to reconstruct (without: only show the config)")
    ap.add_argument("--out", type=Path, default=Path("example_out/03_custom_config"))
    args = ap.parse_args()

    conf = load_yaml(args.config)                        # unknown keys are an error naming the key
    replace_path(conf, "fusion.conf_threshold", 0.6)     # what --set fusion.conf_threshold=0.6 does
    print("\n".join(differences(conf, PipelineConfig())))
    dump_yaml(conf, args.out / "resolved_config.yaml")
    print(f"resolved config → {args.out / 'resolved_config.yaml'}")
    if args.images is not None:
        run(args.images, args.out / "recon", conf, RunOptions(mesh=True))


if __name__ == "__main__":
    main()
