"""`expertpid tune`: the command line of an acquisition (app.tune.fair: the PID, then the
table from Table 1 and from the tuned PID, chosen on validation), its check on every split
(app.tune.check), its outputs (a library version or a document file, app.tune.output), its
report (app.tune.report) and its cluster (app.tune.cluster). Every bad input is checked before
the search starts: one message, exit status 2, nothing stored.

The default (no flags) is the plan of docs/tuning.md: train on seven families (seeds 0-2),
validate on fresh seeds of them (100-109), test on all eight families at seeds 200-203, the
family `jumps` left out of training and validation."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from app.kb_source import Source, open_source
from app.tune.objective import TERMS, Weights, parse_harm, parse_tail, parse_weights
from app.tune.search import (
    MODES,
    STARTS,
    TUNED_CONTROLLERS,
    Progress,
    TuneSpec,
    varies_with_seed,
)
from sim.families import FAMILIES
from sim.target import FAMILY_PREFIX

__all__ = ["DEFAULT_TEST", "DEFAULT_TRAIN", "add_parser", "parse_seeds", "run_command"]

DEFAULT_BUDGET = 3000
DEFAULT_SEEDS = 3
LEFT_OUT = ("jumps",)
DEFAULT_TRAIN = tuple(FAMILY_PREFIX + f for f in FAMILIES if f not in LEFT_OUT)
DEFAULT_TEST = tuple(FAMILY_PREFIX + f for f in FAMILIES)
DEFAULT_VALIDATION_SEEDS = "100..109"
DEFAULT_TEST_SEEDS = "200..203"
DEFAULT_TAIL = "cvar:0.25"
DEFAULT_TAIL_WEIGHT = 0.5
DEFAULT_HARM = "5,1.5"
DEFAULT_SMOOTHNESS = 0.1
DEFAULT_PATIENCE = 40
DEFAULT_SIGMA0 = 0.1
DEFAULT_HELD_OUT_SEEDS = 3
CLUSTER_TIMEOUT_S = 5.0
MAX_SEED_LIST = 1000


def add_parser(sub: Any, add_run_options: Any, whole: Any) -> None:
    """The `tune` subcommand; its run options (duration, vehicle, smoothing...) are the
    RunOptions flags, less scenario, controller and seed."""
    p = sub.add_parser(
        "tune",
        help="acquire a knowledge base's gains (CMA-ES) on training flights, chosen on "
        "validation flights, checked on test flights",
        description="Tune the fixed-gain PID, then the rule table from Table 1 and from the "
        "tuned PID, on training flights; keep what is best on validation flights; report "
        "every split against Table 1, the plain PID and the tuned PID (docs/tuning.md).",
    )
    add_run_options(p, exclude=("scenario", "controller", "seed"))
    for action in p._actions:  # the run options' --kb reads files only; tune's also ids
        if action.dest == "kb":
            action.metavar = "ID|FILE.json"
            action.help = "the knowledge base to start from: a library id (with --db) or a file "
            action.help += "(default: Table 1)"
    g = p.add_argument_group("splits")
    g.add_argument(
        "--scenarios",
        default=",".join(DEFAULT_TRAIN),
        metavar="NAME,NAME,..",
        help="training scenarios: built-ins, family:NAME or CSV files (default: every family "
        f"but {', '.join(LEFT_OUT)})",
    )
    g.add_argument(
        "--seeds",
        type=whole(1, 1001),
        default=DEFAULT_SEEDS,
        metavar="N",
        help=f"training seeds 0..N-1 (default {DEFAULT_SEEDS})",
    )
    g.add_argument(
        "--validation",
        default="same",
        metavar="NAME,..|same|none",
        help="validation scenarios, which choose the result (default same: the training "
        "ones whose flight depends on the seed)",
    )
    g.add_argument(
        "--validation-seeds",
        default=DEFAULT_VALIDATION_SEEDS,
        metavar="SEEDS",
        help=f"validation seeds: A..B or A,B,C (default {DEFAULT_VALIDATION_SEEDS})",
    )
    g.add_argument(
        "--test",
        default=",".join(DEFAULT_TEST),
        metavar="NAME,..|none",
        help="test scenarios, never searched, only reported (default: every family)",
    )
    g.add_argument(
        "--test-seeds",
        default=DEFAULT_TEST_SEEDS,
        metavar="SEEDS",
        help=f"test seeds: A..B or A,B,C (default {DEFAULT_TEST_SEEDS})",
    )
    g.add_argument(
        "--held-out-seeds",
        type=whole(0, 101),
        default=DEFAULT_HELD_OUT_SEEDS,
        metavar="N",
        help="with --test none: the report's check on the N seeds after the searched ones "
        f"(default {DEFAULT_HELD_OUT_SEEDS})",
    )
    g.add_argument(
        "--platform-noise",
        action="store_true",
        help="draw each case's motion-capture noise, latency and floor from the platform's "
        "ranges (`expertpid scenarios`)",
    )
    g = p.add_argument_group("objective and limits")
    g.add_argument(
        "--objective",
        default="",
        metavar="TERM=W,..",
        help=f"weights of the terms {', '.join(TERMS)} (default {Weights().text()})",
    )
    g.add_argument(
        "--tail",
        default=DEFAULT_TAIL,
        metavar="none|worst|cvar:A",
        help="the tail term of the aggregate over the cases: the worst case, or the mean of "
        f"the worst share A of them (default {DEFAULT_TAIL})",
    )
    g.add_argument(
        "--tail-weight",
        default=str(DEFAULT_TAIL_WEIGHT),
        metavar="W",
        help=f"J = (1 - W) mean + W tail, W in [0, 1] (default {DEFAULT_TAIL_WEIGHT:g})",
    )
    g.add_argument(
        "--harm",
        default=DEFAULT_HARM,
        metavar="PCT,MULT[,family|case]|off",
        help="do no harm: on each validation family's mean (case: on every validation case), "
        "no metric more than PCT %% worse than the start's, the jumps at most MULT x "
        f"(default {DEFAULT_HARM}: family means)",
    )
    g.add_argument(
        "--smoothness",
        default=str(DEFAULT_SMOOTHNESS),
        metavar="MU",
        help="penalty on gain differences between neighbouring cells "
        f"(default {DEFAULT_SMOOTHNESS:g})",
    )
    g = p.add_argument_group("search")
    g.add_argument("--db", metavar="URL", help="database of the library (as `serve` takes it)")
    g.add_argument(
        "--budget",
        type=whole(0),
        default=DEFAULT_BUDGET,
        metavar="EVALS",
        help=f"candidate evaluations of each search, at least 2 (default {DEFAULT_BUDGET})",
    )
    g.add_argument(
        "--search-from",
        dest="search_start",
        choices=STARTS,
        default="both",
        help="the table's search starts from Table 1 (table), the tuned PID in every cell "
        "(pid) or both, the better on validation kept (default both)",
    )
    g.add_argument(
        "--patience",
        type=whole(0, 1_000_001),
        default=DEFAULT_PATIENCE,
        metavar="GENS",
        help="stop when validation has not improved for GENS generations; 0: never "
        f"(default {DEFAULT_PATIENCE})",
    )
    g.add_argument(
        "--validate-top",
        type=whole(1, 101),
        default=3,
        metavar="M",
        help="candidates of each generation validated: its M best on training (default 3)",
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
        help="expert-smooth: the rule table (and the PID first); pid: the fixed-gain PID alone",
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
        "--sigma0",
        default=str(DEFAULT_SIGMA0),
        metavar="S",
        help=f"CMA-ES's first step, in units of each gain's start (default {DEFAULT_SIGMA0:g})",
    )
    g.add_argument("--out", metavar="FILE.json", help="write the tuned knowledge base here")
    g.add_argument("--report", metavar="DIR", help="write a report (Markdown and PNG plots)")
    g.add_argument(
        "--no-baseline",
        action="store_true",
        help="with --search-from table: do not tune the fixed-gain PID for the comparison",
    )
    g.add_argument(
        "--cluster",
        metavar="tcp://HOST:PORT",
        help="evaluate the candidates on a Dask cluster (EXPERTPID_CLUSTER)",
    )
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run_command)


def parse_seeds(text: str) -> tuple[int, ...]:
    """`A..B` (both included) or `A,B,C`: whole numbers in [0, 2^63), each once, at most
    MAX_SEED_LIST; ValueError saying what is wrong."""
    text = text.strip()
    if not text:
        raise ValueError("name at least one seed (A..B or A,B,C)")
    lo, sep, hi = text.partition("..")
    try:
        if sep:
            a, b = int(lo), int(hi)
            if b < a:
                raise ValueError(f"{text!r}: the range ends before it starts")
            if b - a + 1 > MAX_SEED_LIST:
                raise ValueError(f"{text!r}: at most {MAX_SEED_LIST} seeds")
            seeds = tuple(range(a, b + 1))
        else:
            seeds = tuple(int(p) for p in text.split(","))
    except ValueError as exc:
        if "range" in str(exc) or "at most" in str(exc):
            raise
        raise ValueError(f"{text!r} is not A..B or A,B,C (whole numbers)") from None
    if len(seeds) > MAX_SEED_LIST:
        raise ValueError(f"at most {MAX_SEED_LIST} seeds (got {len(seeds)})")
    if any(not (0 <= v < 2**63) for v in seeds):
        raise ValueError(f"{text!r}: each seed must be in [0, 2^63)")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{text!r}: each seed once")
    return seeds


def _names(text: str, flag: str, error: type[Exception], same: tuple[str, ...] = ()
           ) -> tuple[str, ...]:  # fmt: skip
    t = text.strip()
    if t == "none":
        return ()
    if t == "same":
        return same
    names = tuple(s.strip() for s in t.split(",") if s.strip())
    if not names:
        raise error(f"{flag}: name at least one scenario (or none)")
    return names


def _number(text: str, flag: str, error: type[Exception]) -> float:
    try:
        return float(text)
    except ValueError:
        raise error(f"{flag}: {text!r} is not a number") from None


FLAGS = {
    "tune": "--tune",
    "controller": "--controller",
    "validation_seeds": "--validation-seeds",
    "test_seeds": "--test-seeds",
    "validate_top": "--validate-top",
    "start": "--search-from",
}


def tune_spec(args: argparse.Namespace, base: Any, error: type[Exception]) -> TuneSpec:
    scenarios = _names(args.scenarios, "--scenarios", error)
    if not scenarios:
        raise error("--scenarios: name at least one scenario to train on")
    seeded = tuple(s for s in scenarios  # validating on a flight no seed changes is no check
                   if varies_with_seed(s, base, args.platform_noise))  # fmt: skip
    validation = _names(args.validation, "--validation", error, seeded)
    test = _names(args.test, "--test", error)
    seeds: dict[str, tuple[int, ...]] = {}
    for flag, text, names in (("--validation-seeds", args.validation_seeds, validation),
                              ("--test-seeds", args.test_seeds, test)):  # fmt: skip
        try:
            seeds[flag] = parse_seeds(text) if names else ()
        except ValueError as exc:
            raise error(f"{flag}: {exc}") from None
    try:
        weights = parse_weights(args.objective)
    except ValueError as exc:
        raise error(f"--objective: {exc}") from None
    try:
        aggregate = parse_tail(args.tail, _number(args.tail_weight, "--tail-weight", error))
    except ValueError as exc:
        flag = "--tail-weight" if str(exc).startswith("tail weight") else "--tail"
        raise error(f"{flag}: {str(exc).removeprefix('tail weight: ').removeprefix('tail: ')}"
                    ) from None  # fmt: skip
    try:
        harm = parse_harm(args.harm)
    except ValueError as exc:
        raise error(f"--harm: {exc}") from None
    spec = TuneSpec(
        scenarios=scenarios,
        seeds=args.seeds,
        budget=args.budget,
        weights=weights,
        mode=args.mode,
        controller=args.tuned_controller,
        seed=args.search_seed,
        popsize=args.popsize,
        sigma0=_number(args.sigma0, "--sigma0", error),
        base=base,
        validation=validation,
        validation_seeds=seeds["--validation-seeds"],
        test=test,
        test_seeds=seeds["--test-seeds"],
        aggregate=aggregate,
        harm=harm,
        smoothness=_number(args.smoothness, "--smoothness", error),
        patience=args.patience if validation else 0,
        validate_top=args.validate_top,
        platform_noise=args.platform_noise,
        start=args.search_start,
    )
    try:
        spec.validate()
    except ValueError as exc:
        field, _, reason = str(exc).partition(": ")
        flag = FLAGS.get(field, f"--{field}")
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

    def describe(self, name: str) -> None:
        if self.bar is not None:
            from app.tune.report import SEARCH_LABELS

            self.bar.set_description(f"tune: {SEARCH_LABELS[name]}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _base_spec(args: argparse.Namespace) -> Any:
    """The run options of the cases (duration, vehicle, noise...), as `run` reads them."""
    from app.flags import CliError, run_options

    options = run_options(args, scenario="rear", controller="expert-smooth", seed=0)
    try:
        return options.to_run_spec()
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run_command(args: argparse.Namespace) -> int:
    from app.flags import CliError

    spec = tune_spec(args, _base_spec(args), CliError)
    source = open_source(args, CliError)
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
    from app.tune.search import split_cases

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
    for split, flag in (("train", "--scenarios"), ("validation", "--validation"),
                        ("test", "--test")):  # fmt: skip
        try:
            split_cases(spec, split, table, "expert-smooth")  # a bad option or CSV: before work
        except ValueError as exc:
            raise CliError(f"{flag}: {exc}") from None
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

    from app.tune.fair import acquire, searches_of

    baseline = not args.no_baseline
    bar = _Bar(spec.budget * len(searches_of(spec, baseline)), not args.quiet)
    try:
        kw: dict[str, Any] = {} if factory is None else {"evaluator_factory": factory}
        acq = acquire(spec, table, on_progress=bar, baseline=baseline, on_search=bar.describe,
                      **kw)  # fmt: skip
    finally:
        bar.close()
        if client is not None:
            client.close()
    _summary(acq, source.label)
    from app.tune.output import acquisition_summary, tuned_document

    doc = tuned_document(source.document, acq.chosen, source.label, acquisition_summary(acq))
    code = _write_result(args, source, doc, spec, CliError)
    if args.report:
        from app.tune.check import check
        from app.tune.report import write_report

        chk = check(spec, table, _tuned_table(table, acq), _tuned_pid(acq),
                    held_out_seeds=args.held_out_seeds)  # fmt: skip
        path = write_report(args.report, source.document, acq, chk)
        print(f"report: {path}")
    return code


def _tuned_table(table: Any, acq: Any) -> Any:
    from app.tune.search import tuned_table

    return None if acq.spec.controller == "pid" else tuned_table(table, acq.chosen)


def _tuned_pid(acq: Any) -> tuple[float, ...] | None:
    return None if acq.pid is None else tuple(float(g) for g in acq.pid.gains[0, 0])


def _summary(acq: Any, label: str) -> None:
    from app.tune.report import SEARCH_LABELS

    for key, r in (("pid", acq.pid), ("table", acq.from_reference), ("pid-table", acq.from_pid)):
        if r is None:
            continue
        val = ""
        if r.validation_objective is not None:
            val = (f", validation {r.validation_objective:.4f} (start "
                   f"{r.start_validation_objective:.4f})")  # fmt: skip
            if r.feasible is False:
                val += ", breaks a do-no-harm limit"
        print(
            f"{SEARCH_LABELS[key]}: objective {r.objective:.4f} (start {r.start_objective:.4f}; "
            f"1 = Table 1){val}, {r.evaluations} evaluations in {r.generations} generations, "
            f"{r.wall_s:.1f} s; stopped: {r.stop_reason}"
        )
    what = "fixed-gain PID" if acq.spec.controller == "pid" else "knowledge base"
    kept = "" if acq.spec.controller == "pid" else f", the table started from {acq.chosen_start}"
    print(f"tuned {what} from {label}{kept}: objective {acq.chosen.objective:.4f} "
          f"(chosen on {acq.chosen.selected_by}), {acq.wall_s:.1f} s in all")  # fmt: skip


def _free_name(stem: str) -> str:
    """`stem.json`, or `stem-2.json`, ... : a file name in the current directory that is
    not taken."""
    name, k = f"{stem}.json", 1
    while os.path.lexists(name):
        k += 1
        name = f"{stem}-{k}.json"
    return name


def _write_result(args: argparse.Namespace, source: Source, doc: Any, spec: TuneSpec,
                  error: type[Exception]) -> int:  # fmt: skip
    """Write the document where it goes: 0, or 1 when the library would not take it (then
    it is written to a file of its own, named in the message)."""
    from kb.document import dump_document

    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as f:
                f.write(dump_document(doc))
        except OSError as exc:
            raise error(f"--out: {args.out}: {exc.strerror}") from None
        print(f"written: {args.out}")
        return 0
    if source.kb_id is None or spec.controller == "pid":
        return 0
    from kb.store import NotFound, PreconditionFailed

    try:
        stored = source.store.update(
            source.kb_id, lambda _current: doc, frozenset({source.etag}), "replace"
        )
    except (PreconditionFailed, NotFound) as exc:
        why = ("conflict: it was changed while tuning" if isinstance(exc, PreconditionFailed)
               else "it was deleted while tuning")  # fmt: skip
        path = _free_name(f"tuned-{source.kb_id}")
        try:
            with open(path, "x", encoding="utf-8") as f:
                f.write(dump_document(doc))
        except OSError as err:
            raise error(f"--kb: done, not stored ({why}), and the tuned knowledge base could "
                        f"not be written to {path}: {err.strerror}") from None  # fmt: skip
        print(f"expertpid: done, not stored: {source.kb_id}: {why}; the tuned knowledge base "
              f"is in {path} (store it with the library's import, or run again)",
              file=sys.stderr)  # fmt: skip
        return 1
    print(f"stored: knowledge base {source.kb_id} version {stored.version}")
    return 0
