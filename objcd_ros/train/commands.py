"""CLI: ``objcd train``, ``objcd eval``, ``objcd tune`` and ``objcd export-model``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List

METHOD_NAMES = "nn,enn,gmn,egmnet_fc,egmnet_dt"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train OBJ-CDNet from a training config",
                       description="Train OBJ-CDNet (config/train/NAME.yaml) into a run folder: CSV log, "
                                   "progress bar, periodic safetensors checkpoints; --resume continues "
                                   "exactly from the last checkpoint.")
    p.add_argument("--config", required=True, help="training config YAML (config/train/*.yaml)")
    p.add_argument("-o", "--out", help="run folder (default runs/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's latest checkpoint")
    p.add_argument("--init", metavar="WEIGHTS",
                   help="start a new run from exported model weights (e.g. objcd_ros/models/default.safetensors): "
                        "step 0, fresh optimizer; for continuing when the run folder is gone")
    p.add_argument("--steps", type=int, help="override the config's total steps")
    p.add_argument("--threads", type=int, help="override the config's torch threads")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=_train)

    p = sub.add_parser("eval", help="evaluate trained weights on a dataset, per viewpoint set",
                       description="Matching accuracy (gt and detected boxes), detector AP50 per class, "
                                   "change-mask mIoU, object-level change P/R/F1, latency; writes "
                                   "results.md, results.csv and results.png.")
    p.add_argument("--data", required=True, help="dataset folder in our format")
    p.add_argument("--weights", default=None,
                   help="model .safetensors, or a comma list with one file per method (default: the shipped model)")
    p.add_argument("--methods", default="egmnet_dt", help=f"comma list of {METHOD_NAMES} (default egmnet_dt)")
    p.add_argument("-o", "--out", default="eval", help="report folder (default ./eval)")
    p.add_argument("--limit", type=int, help="evaluate about this many pairs, spread over the sets")
    p.add_argument("--sets", help="viewpoint sets, e.g. 2,4 (default all)")
    p.add_argument("--set", "--override", dest="override", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE",
                   help="model config setting for this evaluation (not architecture), e.g. epipolar_norm=box_i")
    p.add_argument("--gt-only", action="store_true",
                   help="only the figures on ground-truth boxes (matching accuracy, mIoU): no detection passes")
    p.add_argument("--export-socd", metavar="OUT.json",
                   help="also write the predicted changed objects in the COCO results format of the SOCD "
                        "authors' evaluator (and OUT.gt.json, their ground truth); see docs/real-data.md")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=_eval)

    p = sub.add_parser("tune", help="choose the inference thresholds on a validation split (k-fold CV)",
                       description="Detect once per pair, then score every setting of a grid of score "
                                   "threshold x class-agnostic NMS x gamma x change threshold like objcd eval "
                                   "(object-level change P/R/F1); pick the best mean F1 over k folds of pairs "
                                   "and print the export-model line that ships it. Writes results.md, "
                                   "results.csv and results.json.")
    p.add_argument("--data", required=True, help="validation dataset folder in our format")
    p.add_argument("--weights", default=None,
                   help="model .safetensors, its .yaml beside it (default: the shipped model)")
    p.add_argument("--limit", type=int, help="about this many pairs, spread over the sets (as in objcd eval)")
    p.add_argument("--folds", type=int, default=3, help="cross-validation folds (default 3)")
    p.add_argument("--score", help="score thresholds, comma list (default 0.3,0.4,0.5,0.6,0.7)")
    p.add_argument("--nms", help="class-agnostic NMS IoUs, 0 = off (default 0,0.3,0.5)")
    p.add_argument("--gamma", help="match thresholds: gamma, or sinkhorn_threshold for dustbin models "
                                   "(default 0.5,0.7,0.9)")
    p.add_argument("--change-threshold", help="change score thresholds (default 0.05,0.2,0.5 for a distance, "
                                              "0.3,0.5,0.7,0.9 for a model whose change score is a probability)")
    p.add_argument("-o", "--out", default="tune", help="report folder (default ./tune)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=_tune)

    p = sub.add_parser("train-change", help="train the change head alone on a frozen model's cached RoI features",
                       description="Pool every ground-truth object of the training and validation pairs once with "
                                   "the frozen detector of WEIGHTS (the exact box and jittered copies), train the "
                                   "projection change head on balanced batches of changed / unchanged matched "
                                   "pairs, keep the step of the best validation ROC AUC, calibrate its "
                                   "probability on validation, and write the model with the new head.")
    p.add_argument("--weights", required=True, help="model .safetensors whose detector, attention and matcher are kept")
    p.add_argument("--data", required=True, help="training dataset folder(s), comma-separated")
    p.add_argument("--val", required=True, help="validation dataset folder (best step and calibration)")
    p.add_argument("--out", required=True, help="run folder: cache/, log.jsonl, model/default.safetensors")
    p.add_argument("--cache", help="cache folder, one sub-folder per dataset folder name (default OUT/cache)")
    p.add_argument("--limit", type=int, help="use the first N pairs of each training folder")
    p.add_argument("--variants", type=int, default=3, help="box variants per training object (1 = exact only)")
    p.add_argument("--photo", type=int, default=0, help="photometric variants per training object (one more "
                                                        "backbone pass each; default 0)")
    p.add_argument("--jitter", type=float, default=0.05, help="box jitter sigma, a fraction of the box size")
    p.add_argument("--dim", type=int, default=64, help="width of the learned projection")
    p.add_argument("--hidden", type=int, default=32, help="width of the change attention's hidden layer")
    p.add_argument("--no-pixels", action="store_true", help="do not embed the objects' pixels")
    p.add_argument("--pixel-size", type=int, default=16, choices=(16, 32), help="side of the pixel patches")
    p.add_argument("--features", default="distance", choices=("distance", "difference"),
                   help="the probability from the distance, or from an MLP on the embeddings' difference")
    p.add_argument("--dropout", type=float, default=0.0, help="dropout of the embedded vectors in training")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--batch-size", type=int, default=128, help="pairs per batch, half changed (default 128)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay (default 1e-4)")
    p.add_argument("--margin", type=float, default=1.0, help="contrastive margin on d in [0, 4] (the paper's 0.1 "
                                                             "is inactive at this scale)")
    p.add_argument("--photo-prob", type=float, default=0.0, help="share of pairs with one photometric view")
    p.add_argument("--hard-share", type=float, default=0.0, help="share of the unchanged half of a batch drawn "
                                                                 "from the highest-scoring unchanged pairs")
    p.add_argument("--eval-every", type=int, default=250, help="validation every N steps (default 250)")
    p.add_argument("--patience", type=int, default=0, help="stop after N validations without a better AUC")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=_train_change)

    p = sub.add_parser("fit-combiner", help="fit the change combiner (a logistic regression over the change "
                                            "head's distance, the boxes and the pixel patches) on dataset folders",
                       description="Score every ground-truth match of DATA with the frozen model of WEIGHTS, fit "
                                   "the class-balanced logistic change combiner (docs/model.md) and write the "
                                   "model with change_combiner: logistic to OUT. Fit on folders the change head "
                                   "never trained on.")
    p.add_argument("--weights", required=True, help="model .safetensors with a projection change head with pixels")
    p.add_argument("--data", required=True, help="dataset folder(s), comma-separated")
    p.add_argument("--out", required=True, help="output folder: default.safetensors + default.yaml")
    p.add_argument("--lam", type=float, default=1e-2, help="L2 weight on the standardised weights (default 0.01)")
    p.add_argument("--threshold", type=float, default=0.5, help="change_threshold of the written model "
                                                                "(default 0.5, the balanced point)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=_fit_combiner)

    p = sub.add_parser("export-model", help="turn a training checkpoint into shipped model files",
                       description="Write NAME.safetensors + NAME.yaml (objcd_ros.model.weights format) from "
                                   "a checkpoint file or a run folder (its latest checkpoint), or re-export "
                                   "an exported model file with other inference settings (--set).")
    p.add_argument("checkpoint", help="checkpoint .safetensors, run folder, or exported model .safetensors")
    p.add_argument("-o", "--out", required=True, help="output folder (e.g. objcd_ros/models/) or .safetensors path")
    p.add_argument("--name", default="default", help="file stem in the output folder (default 'default')")
    p.add_argument("--calibrate", help="dataset folder to refit the match gate on first (validation split)")
    p.add_argument("--calibrate-pairs", type=int, default=64, help="pairs used by --calibrate (default 64)")
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help=f"an inference setting written into the model file ({', '.join(EXPORT_SETTINGS)})")
    p.set_defaults(func=_export)


#: model settings export-model --set may change: inference decisions only, never the architecture
EXPORT_SETTINGS = ("score_threshold", "class_agnostic_nms", "detections_per_image", "gamma", "change_threshold",
                   "mask_threshold", "sinkhorn_threshold", "rpn_pre_nms_test", "rpn_post_nms_test", "training_data")


def _key_values(items: List[str], flag: str) -> Dict[str, Any]:
    """KEY=VALUE strings (VALUE parsed as YAML) -> dict; a clear error for anything else."""
    import yaml

    out: Dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"{flag} needs KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def _train(args: argparse.Namespace) -> int:
    from .config import TrainConfig
    from .loop import train

    cfg = TrainConfig.from_file(args.config)
    if args.steps is not None:
        cfg.steps = args.steps
    if args.threads is not None:
        cfg.threads = args.threads
    cfg.__post_init__()
    out = Path(args.out) if args.out else Path("runs") / Path(args.config).stem
    if args.init and not Path(args.init).is_file():
        raise FileNotFoundError(f"--init: no such weights file: {args.init}")
    s = train(cfg, out, resume=args.resume, progress=not args.no_progress, init=args.init)
    print(f"trained {s['step']}/{s['steps']} steps in {s['wall_s']:.0f} s; loss {s['first_loss']:.3f} -> "
          f"{s['last_loss_ema']:.3f} (running mean); checkpoint {s['checkpoint']}")
    if "val" in s:
        print("validation: " + json.dumps({k: round(v, 4) for k, v in s["val"].items()}))
    return 0


def _shipped() -> Path:
    from ..model.shipped import default_weights_path

    return default_weights_path()


def _train_change(args: argparse.Namespace) -> int:
    from .change_head import CacheSpec, ChangeHeadConfig, HeadSpec, run_change_training

    cfg = ChangeHeadConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, margin=args.margin,
                           weight_decay=args.weight_decay, eval_every=args.eval_every, seed=args.seed,
                           threads=args.threads, patience=args.patience, photo_prob=args.photo_prob,
                           hard_share=args.hard_share)
    spec = HeadSpec(args.dim, args.hidden, not args.no_pixels, args.pixel_size, args.features, args.dropout)
    caches = CacheSpec(args.variants, args.photo, args.jitter, args.limit, Path(args.cache) if args.cache else None)
    data = [Path(d.strip()) for d in args.data.split(",") if d.strip()]
    for d in data + [Path(args.val)]:
        if not (d / "dataset.json").is_file():
            raise FileNotFoundError(f"not a dataset folder (no dataset.json): {d}")
    s = run_change_training(Path(args.weights), data, Path(args.val), Path(args.out), cfg, spec, caches,
                            progress=not args.no_progress)
    print(f"change head: best validation AUC {s['best']['auc']:.3f} at step {s['best']['step']} "
          f"({s['wall_s']:.0f} s); calibrated w_d {s['calibration']['w_d']:.3f}, b_d {s['calibration']['b_d']:.3f}; "
          f"wrote {s['model']}")
    return 0


def _fit_combiner(args: argparse.Namespace) -> int:
    import torch

    from .change_combiner import run_fit

    torch.set_num_threads(max(1, args.threads))
    data = [Path(d.strip()) for d in args.data.split(",") if d.strip()]
    for d in data:
        if not (d / "dataset.json").is_file():
            raise FileNotFoundError(f"not a dataset folder (no dataset.json): {d}")
    if not 0.0 <= args.threshold <= 1.0:
        raise ValueError(f"--threshold is a probability, got {args.threshold}")
    s = run_fit(Path(args.weights), data, Path(args.out), args.lam, args.threshold, progress=not args.no_progress)
    h, c = s["head"], s["combiner"]
    print(f"change combiner on {s['pairs']} matches ({s['changed']} changed; in sample): AUC {h['auc']:.3f} -> "
          f"{c['auc']:.3f}, same category {h['auc_same']:.3f} -> {c['auc_same']:.3f}, recall at precision 0.8 "
          f"{h['r_at_p80']:.3f} -> {c['r_at_p80']:.3f}")
    print("weights " + ", ".join(f"{k} {v:.4f}" for k, v in s["weights"].items()) + f"; bias {s['bias']:.4f}")
    print(f"wrote {s['model']}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    import torch

    from ..data.camera import parse_sets
    from .evaluate import evaluate
    from .report import write_report

    torch.set_num_threads(max(1, args.threads))
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHOD_NAMES.split(",")]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {METHOD_NAMES}")
    weights = [Path(w) for w in (args.weights or str(_shipped())).split(",")]
    for w in weights:
        if not w.is_file():
            raise FileNotFoundError(f"weights file not found: {w}")
    sets = None if not args.sets else parse_sets(args.sets)
    overrides = _key_values(args.override, "--override")
    export = Path(args.export_socd) if getattr(args, "export_socd", None) else None
    if export is not None and args.gt_only:
        raise ValueError("--export-socd needs the detection pass (drop --gt-only)")
    if export is not None and not export.resolve().parent.is_dir():
        raise ValueError(f"--export-socd {export}: folder {export.resolve().parent} does not exist")
    rows = evaluate(Path(args.data), weights, methods, args.limit, sets, progress=not args.no_progress,
                    overrides=overrides, gt_only=args.gt_only, export_socd=export)
    paths = write_report(rows, Path(args.out), f"objcd eval: {args.data}")
    for r in rows:
        if r["set"] == "all":
            print(f"{r['method']}: acc gt {r['acc_gt']:.3f}, acc det {r['acc_det']:.3f}, AP50 {r['ap50']:.3f}, "
                  f"mIoU det {r['miou_det']:.3f}, change F1 {r['change_f1']:.3f}, "
                  f"COCO-style change P/R/F1@0.5 {r['coco_p50']:.3f}/{r['coco_r50']:.3f}/{r['coco_f1_50']:.3f}; "
                  f"change net on correct gt pairs: AUC {r['cn_auc']:.3f} (same category {r['cn_auc_same']:.3f}), "
                  f"P {r['cn_p']:.3f} R {r['cn_r']:.3f}")
    print(f"wrote {paths['md']}, {paths['csv']}, {paths['png']}")
    return 0


def _tune(args: argparse.Namespace) -> int:
    import torch

    from .tune import parse_values, summary, tune, write_report

    grid = {axis: parse_values(text, flag, axis) for axis, flag, text in (
        ("score_threshold", "--score", args.score), ("class_agnostic_nms", "--nms", args.nms),
        ("gamma", "--gamma", args.gamma), ("change_threshold", "--change-threshold", args.change_threshold))
        if text is not None}
    torch.set_num_threads(max(1, args.threads))
    result = tune(Path(args.data), Path(args.weights or _shipped()), grid, args.limit, args.folds, progress=not args.no_progress)
    paths = write_report(result, Path(args.out))
    print(summary(result))
    print(f"wrote {paths['md']}, {paths['csv']}, {paths['json']}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from ..model.weights import save
    from .checkpoint import model_from_checkpoint

    settings = _key_values(args.set, "--set")
    bad = sorted(set(settings) - set(EXPORT_SETTINGS))
    if bad:
        raise ValueError(f"--set: {', '.join(bad)} cannot be set at export; choose from {', '.join(EXPORT_SETTINGS)}")
    if _is_exported_model(Path(args.checkpoint)):
        from ..model.weights import load

        model, what = load(args.checkpoint), f"model {args.checkpoint}"
    else:
        model, _, meta = model_from_checkpoint(args.checkpoint)
        what = f"step {meta['step']}"
    if settings:
        import dataclasses

        from ..model.objcdnet import OBJCDNet

        for k, v in settings.items():  # the field's own type: YAML reads '1e-3' as a string
            kind = type(getattr(model.cfg, k))
            try:
                if isinstance(v, bool) or v is None:
                    raise TypeError
                settings[k] = kind(v)
            except (TypeError, ValueError):
                raise ValueError(f"--set {k}: needs a {kind.__name__}, got {v!r}") from None
        state = model.state_dict()
        model = OBJCDNet(dataclasses.replace(model.cfg, **settings), load_pretrained=False)
        model.load_state_dict(state)
    if args.calibrate:
        from .calibrate import calibrate_on

        info = calibrate_on(model, args.calibrate, args.calibrate_pairs)
        print("gate calibration: " + json.dumps({k: round(v, 4) if isinstance(v, float) else v
                                                 for k, v in info.items()}), file=sys.stderr)
    out = Path(args.out)
    path = save(model.eval(), out if out.suffix == ".safetensors" else out / f"{args.name}.safetensors")
    mb = path.stat().st_size / 1e6
    print(f"exported {what} to {path} ({mb:.1f} MB) and {path.with_suffix('.yaml')}")
    return 0


def _is_exported_model(path: Path) -> bool:
    """Whether ``path`` is an exported model file (``objcd_ros.model.weights``), not a checkpoint."""
    if not path.is_file():
        return False
    from safetensors import SafetensorError, safe_open

    from ..model.weights import FORMAT

    try:
        with safe_open(str(path), framework="pt") as f:
            return (f.metadata() or {}).get("format") == FORMAT
    except (SafetensorError, OSError, ValueError):
        return False
