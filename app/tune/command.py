"""`expertpid tune`: the command line of the search (app.tune.search), its outputs (a library
version or a document file, app.tune.output), its report (app.tune.report) and its cluster
(app.tune.cluster). Every bad input is checked before the search starts: one message, exit
status 2, nothing stored."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from dataclasses import dataclass
from typing import Any

from app.tune.objective import TERMS, Weights, parse_weights
from app.tune.search import MODES, TUNED_CONTROLLERS, Progress, TuneResult, TuneSpec

__all__ = ["add_parser", "run_command"]

DEFAULT_BUDGET = 300
DEFAULT_HELD_OUT_SEEDS = 3
CLUSTER_TIMEOUT_S = 5.0


def add_parser(sub: Any, add_run_options: Any, whole: Any) -> None:
    """The `tune` subcommand; its run options (duration, vehicle, smoothing...) are the
    RunOptions flags, less scenario, controller and seed."""
    p = sub.add_parser(
        "tune",
        help="tune a knowledge base's gains (CMA-ES) on scenarios and seeds",
        description="Search the gains (and thresholds) that minimise an objective built from "
        "the paper's four metrics and the largest control jump at rule switches.",
    )
    add_run_options(p, exclude=("scenario", "controller", "seed"))
    for action in p._actions:  # the run options' --kb reads files only; tune's also ids
        if action.dest == "kb":
            action.metavar = "ID|FILE.json"
            action.help = "the knowledge base to start from: a library id (with --db) or a file "
            action.help += "(default: Table 1)"
    g = p.add_argument_group("search")
    g.add_argument("--db", metavar="URL", help="database of the library (as `serve` takes it)")
    g.add_argument(
        "--scenarios",
        default="rear,random",
        metavar="NAME,NAME,..",
        help="scenarios searched on (default rear,random)",
    )
    g.add_argument(
        "--seeds",
        type=whole(1, 1001),
        default=1,
        metavar="N",
        help="seeds 0..N-1 of each seeded scenario (default 1)",
    )
    g.add_argument(
        "--budget",
        type=whole(0),
        default=DEFAULT_BUDGET,
        metavar="EVALS",
        help=f"candidate evaluations, at least 2 (default {DEFAULT_BUDGET})",
    )
    g.add_argument(
        "--objective",
        default="",
        metavar="TERM=W,..",
        help=f"weights of the terms {', '.join(TERMS)} (default {Weights().text()})",
    )
    g.add_argument(
        "--tune",
        dest="mode",
        choices=MODES,
        default="gains",
        help="what is searched (default gains)",
    )
    g.add_argument(
        "--controller",
        dest="tuned_controller",
        choices=TUNED_CONTROLLERS,
        default="expert-smooth",
        help="expert-smooth: the rule table; pid: the fixed-gain PID, the baseline",
    )
    g.add_argument(
        "--seed",
        dest="search_seed",
        type=whole(0, 2**32),
        default=0,
        metavar="N",
        help="seed of CMA-ES (default 0)",
    )
    g.add_argument(
        "--popsize",
        type=whole(2, 10_001),
        default=None,
        metavar="N",
        help="candidates per generation (default CMA-ES's 4 + 3 ln n)",
    )
    g.add_argument(
        "--held-out-seeds",
        type=whole(0, 101),
        default=DEFAULT_HELD_OUT_SEEDS,
        metavar="N",
        help="seeds after the searched ones for the report's check",
    )
    g.add_argument("--out", metavar="FILE.json", help="write the tuned knowledge base here")
    g.add_argument("--report", metavar="DIR", help="write a report (Markdown and PNG plots)")
    g.add_argument(
        "--no-baseline",
        action="store_true",
        help="in the report, leave out the fixed-gain PID tuned with the same budget",
    )
    g.add_argument(
        "--cluster",
        metavar="tcp://HOST:PORT",
        help="evaluate the candidates on a Dask cluster (EXPERTPID_CLUSTER)",
    )
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run_command)


@dataclass
class Source:
    """Where the starting knowledge base came from, and where the result goes."""

    document: Any
    label: str
    kb_id: str | None = None
    etag: str | None = None
    store: Any = None


def _is_file(text: str) -> bool:
    return text.lower().endswith(".json") or os.path.sep in text or os.path.lexists(text)


def _open_source(args: argparse.Namespace, error: type[Exception]) -> Source:
    import kb

    if not args.kb:
        return Source(kb.default_document(), "Table 1 (kb/data/table1.json)")
    if _is_file(args.kb):
        try:
            return Source(kb.load_document(args.kb), f"file {os.path.basename(args.kb)}")
        except kb.KnowledgeBaseError as exc:
            raise error(str(exc)) from None
    from app.settings import Settings
    from kb.store import KnowledgeBaseStore, NotFound, StoreError

    url = args.db or Settings().database_url()
    try:
        store = KnowledgeBaseStore(url)
        store.migrate()
        stored = store.get(args.kb)
    except NotFound:
        raise error(f"--kb: no knowledge base {args.kb!r} in the library ({url})") from None
    except StoreError as exc:
        raise error(f"--db: {exc}") from None
    label = f"library {args.kb} version {stored.version}"
    return Source(stored.document, label, args.kb, stored.etag, store)


def tune_spec(args: argparse.Namespace, base: Any, error: type[Exception]) -> TuneSpec:
    scenarios = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    try:
        weights = parse_weights(args.objective)
    except ValueError as exc:
        raise error(f"--objective: {exc}") from None
    spec = TuneSpec(
        scenarios=scenarios,
        seeds=args.seeds,
        budget=args.budget,
        weights=weights,
        mode=args.mode,
        controller=args.tuned_controller,
        seed=args.search_seed,
        popsize=args.popsize,
        base=base,
    )
    try:
        spec.validate()
    except ValueError as exc:
        field, _, reason = str(exc).partition(": ")
        flag = {"tune": "--tune", "controller": "--controller"}.get(field, f"--{field}")
        raise error(f"{flag}: {reason}") from None
    return spec


class _Bar:
    """A tqdm progress bar: evaluations of the budget, best objective so far, time left."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total, unit="eval", desc="tune", file=sys.stderr, dynamic_ncols=True
            )

    def __call__(self, p: Progress) -> None:
        if self.bar is not None:
            self.bar.update(p.evaluations - self.bar.n)
            self.bar.set_postfix(best=f"{p.best:.4f}", gen=p.generation)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_command(args: argparse.Namespace) -> int:
    from app.flags import CliError, run_options

    options = run_options(args, scenario="rear", controller="expert-smooth", seed=0)
    try:
        base = options.to_run_spec()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    spec = tune_spec(args, base, CliError)
    source = _open_source(args, CliError)
    try:
        return _tune_from(args, spec, source)
    except KeyboardInterrupt:  # before the first generation: there is no best yet
        print("expertpid: interrupted before the search had a result; nothing written",
              file=sys.stderr)  # fmt: skip
        return 130
    finally:
        if source.store is not None:
            source.store.close()


def _tune_from(args: argparse.Namespace, spec: TuneSpec, source: Source) -> int:
    from app.flags import CliError

    if spec.controller == "pid" and not args.out and not args.report:
        raise CliError(
            "--controller pid: give --out FILE.json or --report DIR (a fixed-gain "
            "PID is not stored as a version of a rule table)"
        )
    if not args.out and source.kb_id is None and not args.report:
        raise CliError("give --out FILE.json (or --kb ID to store a new library version)")
    if args.out and os.path.isdir(args.out):
        raise CliError(f"--out: {args.out} is a directory")
    table = source.document.to_table()
    try:
        from app.tune.search import search_cases

        search_cases(spec, table, "expert-smooth")  # a bad option or CSV: before any work
    except ValueError as exc:
        raise CliError(f"--scenarios: {exc}") from None
    factory: Any = None
    cluster_address = args.cluster or os.environ.get("EXPERTPID_CLUSTER")
    client = None
    if cluster_address:
        from app.tune.cluster import ClusterError, DaskEvaluator, connect

        try:
            client = connect(cluster_address, CLUSTER_TIMEOUT_S)
        except ClusterError as exc:
            raise CliError(f"--cluster: {exc}") from None

        def factory(cases: Any) -> Any:
            return DaskEvaluator(client, cases)

    try:
        result = _search(spec, table, factory, not args.quiet)
        baseline = None
        if args.report and spec.controller != "pid" and not args.no_baseline:
            pid_spec = dataclasses.replace(spec, controller="pid", mode="gains")
            print("the fixed-gain PID with the same budget, for the report:", file=sys.stderr)
            baseline = _search(pid_spec, table, factory, not args.quiet)
    finally:
        if client is not None:
            client.close()
    _summary(result, source.label)
    from app.tune.output import tuned_document

    doc = tuned_document(source.document, result, source.label)
    _write_result(args, source, doc, spec, CliError)
    if args.report:
        from app.tune.report import write_report

        path = write_report(
            args.report, source.document, result, baseline, held_out_seeds=args.held_out_seeds
        )
        print(f"report: {path}")
    return 0


def _search(spec: TuneSpec, table: Any, factory: Any, bar_on: bool) -> TuneResult:
    from app.tune.search import tune

    bar = _Bar(spec.budget, bar_on)
    try:
        if factory is None:
            return tune(spec, table, on_progress=bar)
        return tune(spec, table, evaluator_factory=factory, on_progress=bar)
    finally:
        bar.close()


def _summary(result: TuneResult, label: str) -> None:
    what = "fixed-gain PID" if result.spec.controller == "pid" else "knowledge base"
    print(
        f"tuned {what} from {label}: objective {result.objective:.4f} "
        f"(start {result.start_objective:.4f}; 1 = the starting knowledge base), "
        f"{result.evaluations} evaluations in {result.generations} generations, "
        f"{result.wall_s:.1f} s; stopped: {result.stop_reason}"
    )


def _write_result(args: argparse.Namespace, source: Source, doc: Any, spec: TuneSpec,
                  error: type[Exception]) -> None:  # fmt: skip
    from kb.document import dump_document

    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as f:
                f.write(dump_document(doc))
        except OSError as exc:
            raise error(f"--out: {args.out}: {exc.strerror}") from None
        print(f"written: {args.out}")
        return
    if source.kb_id is None or spec.controller == "pid":
        return
    from kb.store import PreconditionFailed

    try:
        stored = source.store.update(
            source.kb_id, lambda _current: doc, frozenset({source.etag}), "replace"
        )
    except PreconditionFailed:
        raise error(f"--kb: {source.kb_id} was changed while tuning; nothing stored "
                    "(run again, or use --out)") from None  # fmt: skip
    print(f"stored: knowledge base {source.kb_id} version {stored.version}")
