"""`udav tables`: build the paper's named tables from score folders (per_query.csv + manifest)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from eval import tables as T
from eval.outputs import staged_dir
from eval.scoring import load_scores
from eval.stats import SELECTIONS, threshold_sweep
from pipeline.commands._args import int_range
from pipeline.guard import Output, refuse_empty
from scenes.errors import ConfigError
from scenes.methods import HUMAN, MethodKind, families, medoids, sweep_of, try_parse
from scenes.names import check_name

NAMES = ("summary", "finetuning", "latency", "planner", "physical", "crop", "paired", "zeroshot", "closedloop")


def _pairs(items: list[str] | None, flag: str, cast: type = str) -> dict[str, object]:
    out: dict[str, object] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"{flag} {item!r} must be NAME=VALUE.", key=flag)
        try:
            out[name] = cast(value)
        except ValueError:
            raise ConfigError(f"{flag} {item!r}: {value!r} is not a {cast.__name__}.", key=flag) from None
    return out


def _floats(text: str | None, flag: str) -> list[float]:
    if not text:
        return []
    try:
        return [float(t) for t in text.split(",")]
    except ValueError:
        raise ConfigError(f"{flag} {text!r} must be comma-separated numbers.", key=flag) from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tables", help="build named tables (CSV, Markdown, LaTeX, JSON) from score folders",
                       description="Methods are the predictions' 'method' names (scenes/methods.py: human, "
                       "astar, <family>_det, <family>_medoid_k<K>, <family>_udav_tau<tau>). Without --method, "
                       "every scored method is a row, in the paper's order, labelled from its name, and a "
                       "UDAV method's tau is read from its name; --method NAME=LABEL (repeatable, in row "
                       "order) picks and labels rows.")
    p.add_argument("--scores", nargs="+", required=True, type=Path, metavar="DIR",
                   help="score folders written by `udav score`; for --table closedloop, the run's "
                   "closed_loop folders (RUN/closed_loop: per-flight, mode and method rows plus Combined)")
    p.add_argument("--table", required=True, choices=NAMES)
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.add_argument("--method", action="append", metavar="NAME=LABEL",
                   help="method row (planner, finetuning, physical, zeroshot; variants for crop/paired); "
                   "zeroshot default: every <family>_det method (else the family's smallest-K medoid)")
    p.add_argument("--k", action="append", metavar="NAME=K", help="latency table: samples per call")
    p.add_argument("--highlight-k", type=int, default=None, help="latency table: K printed bold")
    p.add_argument("--tau", action="append", metavar="NAME=TAU",
                   help="planner table: tau of a UDAV method (default: the tau its name carries)")
    p.add_argument("--sweep-family", default=None,
                   help="planner table: append the tau sweep of this family (e.g. astar, qwen): nominal = its "
                   "medoid, reconsidered = its smallest-tau UDAV method, taus = its UDAV methods")
    p.add_argument("--sweep-nominal", default=None, help="planner table: nominal (K-medoid) method for the sweep")
    p.add_argument("--sweep-reconsidered", default=None, help="planner table: reconsidered method for the sweep")
    p.add_argument("--sweep-taus", default=None, help="planner table: comma-separated taus")
    p.add_argument("--extra", default="", help="comma-separated traversability columns (planner, physical)")
    p.add_argument("--pathguide", type=int, default=None, help="physical table: PathGuide index to keep")
    p.add_argument("--baseline", default=None, help="crop/paired: the baseline method")
    p.add_argument("--baseline-label", default=None)
    p.add_argument("--nominal", default=None, help="crop/paired: method whose u_max defines the triggered subset")
    p.add_argument("--trigger-tau", type=float, default=None, help="crop/paired: u_max threshold of the subset")
    p.add_argument("--select", choices=SELECTIONS, default=SELECTIONS[0],
                   help="zeroshot table: how the best model is chosen, on the queries the deciding models "
                   "all answered validly. ade-valid (default): most valid answers first, then lowest mean "
                   "ADE on the queries the tied models all answered validly; an invalid answer gives the "
                   "planner no path, so a model valid on only a few easy queries is never best. ade: "
                   "lowest mean ADE on the queries every model with a valid answer answered validly "
                   "(Valid %% only fixes that query set)")
    p.add_argument("--n-boot", type=int_range(100, 1_000_000, "a bootstrap needs resamples"), default=10_000,
                   help="bootstrap resamples of the paired tests (100..1,000,000; default 10,000)")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="bootstrap seed")
    p.add_argument("--force", action="store_true",
                   help="let a table with no rows replace the files of the same name in --out")
    p.add_argument("--name", default=None,
                   help="output file stem, a plain name (no '/', not '..'; default: the table's name)")
    p.set_defaults(func=run, outputs=_outputs)


def _check_name(args: argparse.Namespace) -> None:
    """``--name`` is a file stem inside --out, never a path (:func:`scenes.names.check_name`)."""
    if args.name is not None:
        check_name(args.name, "table name", key="--name",
                   fix="give a plain file stem such as 'summary-v2' (letters, digits, '-', '_' and '.', "
                   "not first); the files are written inside --out, so choose the folder with --out")


def _outputs(args: argparse.Namespace) -> list[Output]:
    _check_name(args)  # before the output guard takes its lock: a bad name writes nothing at all
    return [Output(args.out, "dir", "tables folder")]


def default_rows(df, table: str) -> dict[str, str]:  # type: ignore[no-untyped-def]
    """Rows of a table when no --method is given: every scored method, labelled by its name."""
    names = set(df["method"].astype(str))
    if table == "zeroshot":  # one row per model: its deterministic answers, else its smallest-K medoid
        det = {n for n in names if (m := try_parse(n)) is not None and m.kind is MethodKind.DET}
        fams = {m.family for n in det if (m := try_parse(n)) is not None}
        med = [medoids(names, f)[0] for f in families(list(names), MethodKind.MEDOID) if f not in fams]
        names = det | set(med)
    if table == "planner":
        names.discard(HUMAN)  # the planner table scores against the human PathGuide
    from eval.labels import labels
    from pipeline.planners.registry import family_labels

    return labels(names, family_labels())


def _n_rows(path: Path) -> int:
    """Rows of a table written earlier (its JSON form); 0 when absent or unreadable."""
    try:
        rows = json.loads(path.read_text(encoding="utf-8")).get("rows")
    except (OSError, ValueError, AttributeError):
        return 0
    return len(rows) if isinstance(rows, list) else 0


def _closedloop(args: argparse.Namespace) -> T.ScoreTable:
    from eval.closed_loop import closedloop_labels, closedloop_table, context_lines, load_executions
    from eval.labels import labels
    from pipeline.planners.registry import family_labels

    df, manifests = load_executions(args.scores)
    methods = {k: str(v) for k, v in _pairs(args.method, "--method").items()}
    if not methods:
        names = list(dict.fromkeys(df["method"]))
        methods = closedloop_labels(names, labels(set(names), family_labels()))
    return closedloop_table(df, methods, context_lines(manifests), n_boot=min(args.n_boot, 10_000), seed=args.seed)


def _write(args: argparse.Namespace, table: T.ScoreTable, source: Path) -> int:
    stem = args.name or table.name
    existing = args.out / f"{stem}.json"
    refuse_empty(len(table.rows), f"rows for the {args.table} table", source=source,
                 existing=existing, n_existing=_n_rows(existing), force=args.force)
    with staged_dir(args.out) as tmp:  # all four files written before any replaces an old one
        paths = [args.out / p.name for p in table.write(tmp, stem)]
    print(table.to_markdown())
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def run(args: argparse.Namespace) -> int:
    _check_name(args)
    if args.table == "closedloop":
        return _write(args, _closedloop(args), args.scores[0])
    df, manifests = load_scores(args.scores)
    ctx = T.context_from_manifests(manifests)
    methods = {k: str(v) for k, v in _pairs(args.method, "--method").items()}
    extra = [e for e in args.extra.split(",") if e]
    if not methods and args.table in ("finetuning", "planner", "physical", "zeroshot"):
        methods = default_rows(df, args.table)
    if args.table in ("crop", "paired") and not methods:
        raise ConfigError(f"table {args.table!r} needs --method NAME=LABEL rows (the variants).", key="--method")
    if args.table == "summary":
        table = T.summary_table(df, ctx, methods=methods or None)
    elif args.table == "finetuning":
        table = T.finetuning_table(df, methods, ctx)
    elif args.table == "latency":
        ks = {k: int(v) for k, v in _pairs(args.k, "--k", int).items()}  # type: ignore[call-overload]
        if not ks:
            raise ConfigError("the latency table needs --k NAME=K rows.", key="--k")
        table = T.latency_table(df, ks, ctx, highlight_k=args.highlight_k)
    elif args.table == "planner":
        sweep = None
        if args.sweep_family:
            nominal, recon, taus_sweep = sweep_of(set(df["method"].astype(str)), args.sweep_family)
            sweep = threshold_sweep(df, nominal, recon, taus_sweep)
        elif args.sweep_nominal or args.sweep_reconsidered:
            if not (args.sweep_nominal and args.sweep_reconsidered and args.sweep_taus):
                raise ConfigError("a sweep needs --sweep-nominal, --sweep-reconsidered and --sweep-taus "
                                  "(or --sweep-family).", key="--sweep-taus")
            sweep = threshold_sweep(df, args.sweep_nominal, args.sweep_reconsidered,
                                    _floats(args.sweep_taus, "--sweep-taus"))
        taus = {name: float(m.tau) for name in methods if (m := try_parse(name)) is not None
                and m.kind is MethodKind.UDAV and m.tau is not None}
        taus.update({k: float(v) for k, v in _pairs(args.tau, "--tau", float).items()})  # type: ignore[arg-type]
        table = T.planner_table(df, methods, ctx, taus=taus, sweep=sweep, extra=extra)
    elif args.table == "zeroshot":
        if not methods:
            raise ConfigError("no <family>_det or <family>_medoid_k<K> methods in the scores.", key="--scores",
                              fix="plan the models with `udav plan vlm --models ... --mode deterministic` "
                              "and score the predictions")
        table = T.zeroshot_table(df, methods, ctx, select=args.select, n_boot=min(args.n_boot, 2_000),
                                 seed=args.seed)
    elif args.table == "physical":
        table = T.physical_table(df, methods, ctx, pathguide=args.pathguide, extra=extra)
    else:
        if not args.baseline:
            raise ConfigError(f"table {args.table!r} needs --baseline METHOD.", key="--baseline")
        if args.table == "crop":
            table = T.crop_ablation_table(df, args.baseline, methods, ctx, nominal=args.nominal,
                                          tau=args.trigger_tau,
                                          baseline_label=args.baseline_label or "No additional crop",
                                          n_boot=args.n_boot, seed=args.seed)
        else:
            queries = None
            if args.nominal is not None and args.trigger_tau is not None:
                queries = T.triggered_queries(df, args.nominal, args.trigger_tau)
            table = T.paired_subset_table(df, args.baseline, methods, ctx, queries=queries,
                                          baseline_label=args.baseline_label, n_boot=args.n_boot,
                                          seed=args.seed)
    return _write(args, table, args.scores[0] / "per_query.csv")
