"""train.py's command line: its flags, ``--help`` and one-line errors, read into a config.

Every field of ``TrainConfig`` is a flag, in the groups of ``SECTIONS`` (one box of --help
each), plus the run options of ``RunOptions``; ``parse`` reads a command line over a config
file, a preset or a resumed run's config into a ``TrainConfig`` and the ``RunOptions``, and
checks them. A command line that tyro cannot read is a ``UsageError``, its message one line
(``one_line_error``). ``idb_jax.command`` runs what was read.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import io
import json
import re
import sys
import textwrap
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

import envs
from idb_jax.config import Baseline, TrainConfig
from idb_jax.presets import from_preset


def _json_dict(args: list[str]) -> dict[str, Any]:
    try:
        value = json.loads(args[0])
    except json.JSONDecodeError as e:
        raise ValueError(
            f"--env-kwargs must be a JSON object, e.g. '{{\"num_jobs\": 100}}': {e}"
        ) from None
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {args[0]!r}")
    return value


# --env-kwargs reads a JSON object (tyro would take KEY VALUE pairs of strings)
JSON_DICT = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1,
    metavar="JSON",
    instance_from_str=_json_dict,
    is_instance=lambda x: isinstance(x, dict),
    str_from_instance=lambda x: [json.dumps(x)],
)


@dataclass(frozen=True)
class RunOptions:
    config: Path | None = None
    """Start from the TrainConfig in this JSON file (e.g. a run's config.json); flags given
    alongside override its fields."""
    save_config: Path | None = None
    """Write the config (after the flags) to this JSON file and exit without training."""
    resume: Path | None = None
    """Continue the run in this folder from its last checkpoint (only --num-iterations, to
    extend it, and the speed settings --physics-threads, --unroll, --early-exit may change)."""
    allow_config_change: bool = False
    """With --resume: continue even though the config (flags, an edited config.json) or the
    input data differ from the run's; the changes are printed and recorded in
    RUN/config_changes.jsonl."""
    run_dir: Path | None = None
    """The run folder (default: RUNS_ROOT/ENV-ALGO-BASELINE-DATE-TIME); it must not hold a run
    already (continue one with --resume)."""
    runs_root: Path = Path("runs")
    """Where new run folders go when --run-dir is not given."""
    checkpoint_every: int = 1
    """Checkpoint every this many evaluations (each eval_every iterations); the last
    iteration is always checkpointed."""
    tensorboard: bool = False
    """Also log to RUN/tensorboard (needs pip install -e '.[tensorboard]')."""
    progress: Literal["auto", "bar", "lines", "none"] = "auto"
    """auto: a progress bar on a terminal, one line per evaluation otherwise."""
    sweep: Annotated[
        tuple[tuple[str, ...], ...],
        tyro.conf.UseAppendAction,
        tyro.conf.arg(metavar="FIELD=V1,V2,..."),
    ] = ()
    """FIELD=V1,V2,... (repeatable): every combination x --num-seeds in one program, e.g.
    --sweep entropy_start=1,0.1 (learning rates, entropy, ppo_clip, trpo_max_kl/cg_damping)."""
    test_trace_dir: Path | None = None
    """abr: test on this folder's traces (lines of 'seconds Mbps') instead of the held-out
    Norway traces, one session from the start of each (recorded in env_kwargs: test_trace_dir,
    test_sessions)."""
    test_trace_sample: bool = False
    """abr, with --test-trace-dir: test on --num-test-inputs draws (trace, random offset) from
    its traces, with repeats, instead of one session per trace (test_sessions='sample')."""
    train_trace_dir: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """abr (repeatable): train on every trace of these folders instead of the Norway training
    traces, each draw picking a folder by --train-trace-weight, then one of its traces (the
    trace_dir whose every fifth trace is the test set gives only its other traces); recorded
    in env_kwargs (train_trace_dirs, train_trace_weights)."""
    train_trace_weight: Annotated[tuple[float, ...], tyro.conf.UseAppendAction] = ()
    """abr (repeatable, one per --train-trace-dir, in order): how often a training draw comes
    from each folder (relative); default: by the folders' numbers of traces."""
    compare: tuple[Baseline, ...] = ()
    """Also train these baselines with the same config, seeds and inputs, each in its own run
    folder, and end with one table of all and one figure of their test rewards (in a folder
    compare_<run names> next to the runs), e.g. --baseline meta --compare state."""


# --help shows TrainConfig's fields in these groups, in the dataclass's order: each group
# starts at its first field (idb_jax/config.py's sections) and runs to the next one's.
SECTIONS = {
    "preset": "what to train",
    "num_iterations": "how much",
    "gamma": "the policy update",
    "ppo_clip": "ppo and trpo",
    "value_learning_rate": "baselines",
    "num_test_inputs": "evaluation",
    "unroll": "speed",
}


class UsageError(ValueError):
    """A command line that tyro could not parse (its message made one line)."""


def help_texts(cls: type) -> dict[str, str]:
    """Each field's docstring as one paragraph. tyro keeps a docstring's line breaks where the
    next line is indented (docstring_parser leaves the indentation), so --help wrapped
    mid-sentence; given as ``tyro.conf.arg(help=...)``, the paragraph is wrapped to the
    terminal instead."""
    import docstring_parser

    texts = {}
    for klass in reversed(cls.__mro__):
        if klass.__module__ == "builtins":
            continue
        try:
            params = docstring_parser.parse_from_object(klass).params
        except (OSError, TypeError):  # no source to read: tyro shows no help either
            continue
        for param in params:
            if param.description:
                texts[param.arg_name] = " ".join(param.description.split())
    return texts


def _group(name: str, cls: type, names: list[str]) -> type:
    """A frozen dataclass of ``cls``'s fields ``names`` (their types, defaults and help), which
    tyro shows as one box of --help; the flags keep their names (``OmitArgPrefixes``)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    helps = help_texts(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    specs = []
    for n in names:
        hint = hints[n]
        if cls is TrainConfig and n == "env":  # tyro lists the registered names, and checks
            hint = Literal[tuple(envs.registered())]
        if cls is TrainConfig and n == "env_kwargs":
            hint = Annotated[hint, JSON_DICT]
        f = fields[n]
        default = (
            dataclasses.field(default_factory=f.default_factory)
            if f.default_factory is not dataclasses.MISSING
            else dataclasses.field(default=f.default)
        )
        specs.append((n, Annotated[hint, tyro.conf.arg(help=helps.get(n))], default))
    return dataclasses.make_dataclass(name.replace(" ", "_"), specs, frozen=True)


@functools.cache
def command_class() -> tuple[type, dict[str, tuple[type, list[str]]]]:
    """The dataclass tyro parses: a group of fields per section of ``SECTIONS`` and the run
    options, and ``{attribute: (group class, field names)}``."""
    groups: dict[str, list[str]] = {}
    title = "other"
    for f in dataclasses.fields(TrainConfig):
        title = SECTIONS.get(f.name, title)
        groups.setdefault(title, []).append(f.name)
    parts = {
        t.replace(" ", "_"): (_group(t, TrainConfig, names), names) for t, names in groups.items()
    }
    run_names = [f.name for f in dataclasses.fields(RunOptions)]
    parts["run"] = (_group("run", RunOptions, run_names), run_names)
    specs = []
    for attribute, (group, _) in parts.items():
        title = attribute.replace("_", " ")
        marked = Annotated[group, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name=title)]
        specs.append((attribute, marked, dataclasses.field(default_factory=group)))
    return dataclasses.make_dataclass("Command", specs, frozen=True), parts


def _command_default(cfg: TrainConfig) -> Any:
    command, parts = command_class()
    values = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)}
    values.update({f.name: f.default for f in dataclasses.fields(RunOptions)})
    return command(**{a: g(**{n: values[n] for n in names}) for a, (g, names) in parts.items()})


def _box_contents(printed: str) -> list[str]:
    """The text inside tyro's error box, a line each (indentation kept, relative to the box):
    drawn in UTF-8 (``╭─ title``, ``│ line │``) or, when stdout is not UTF-8, in ASCII (the
    title, a rule of ``-``, then the lines indented by two spaces)."""
    lines = [line.rstrip() for line in re.sub(r"\x1b\[[0-9;]*m", "", printed).splitlines()]
    while lines and not lines[0].strip():
        lines.pop(0)
    if lines and lines[0].lstrip().startswith("╭"):
        return [
            line.strip()[2:-2].rstrip()
            for line in lines[1:]
            if line.strip().startswith("│") and line.strip().endswith("│")
        ]
    if len(lines) > 1 and set(lines[1].strip()) == {"-"}:  # ASCII: the title and a rule
        return [line[2:] for line in lines[2:]]
    return []


def one_line_error(printed: str) -> str:
    """tyro's error box (``Invalid choice``, ``Value error``, ``Unrecognized options``) as one
    line of plain text: its message, the flags it suggests ("Perhaps you meant") and the usage
    of the flag at fault; any other text, in one line."""
    sections: list[list[str]] = [[]]
    for line in _box_contents(printed):
        if line and set(line.strip()) in ({"─"}, {"-"}):  # a rule between sections
            sections.append([])
        else:
            sections[-1].append(line)
    message = " ".join(" ".join(sections[0]).split())
    if not message:
        return " ".join(printed.split())  # not a box after all: its text, in one line
    flag, sep, rest = message.removeprefix("Error parsing ").partition(": ")
    if message.startswith("Error parsing ") and sep:  # "--seed: invalid literal ..."
        message = rest if rest.startswith(flag) else f"{flag}: {rest}"
    for section in sections[1:]:
        head = section[0].strip() if section else ""
        if head == "Perhaps you meant:":  # flags indented by 4, their help by 8
            flags = [x.split()[0] for x in section[1:] if re.match(r"    --\S", x)]
            message += f"; perhaps you meant {', '.join(flags)}" if flags else ""
        elif head == "Argument helptext:" and len(section) > 1:
            message += f" (usage: {section[1].strip()})"
    return message.replace("Unrecognized options:", "unrecognized options:")


def parse_sweep(groups: tuple[tuple[str, ...], ...]) -> dict[str, list[float]]:
    """``{field: values}`` from every ``--sweep`` given (``--sweep a=1,2 b=3`` and ``--sweep
    a=1,2 --sweep b=3`` alike); a field given twice is refused, not overwritten."""
    sweep = {}
    for item in (item for group in groups for item in group):
        name, sep, values = item.partition("=")
        try:
            if not sep:
                raise ValueError
            parsed = [float(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(
                f"--sweep takes FIELD=V1,V2,... with numbers, e.g. entropy_start=1,0.1; "
                f"got {item!r}"
            ) from None
        name = name.strip().replace("-", "_")
        if name in sweep:
            raise ValueError(
                f"--sweep gives {name} twice ({','.join(map(str, sweep[name]))} and {values}); "
                f"give each field once, with all its values: {name}=V1,V2,..."
            )
        sweep[name] = parsed
    return sweep


def compared_configs(cfg: TrainConfig, run: RunOptions) -> dict[str, TrainConfig]:
    """The configs of --compare's baselines (``cfg`` with another baseline), checked."""
    if not run.compare:
        return {}
    if run.resume is not None or run.sweep:
        raise ValueError(
            "--compare trains new runs of one config; it cannot be combined with --resume or "
            "--sweep (resume each run folder on its own)"
        )
    configs = {}
    for baseline in run.compare:
        if baseline == cfg.baseline or baseline in configs:
            raise ValueError(
                f"--compare {baseline} repeats a baseline; give each baseline once, and not "
                f"--baseline ({cfg.baseline}) again"
            )
        configs[baseline] = cfg.replace(baseline=baseline)  # a ValueError names the choices
    return configs


HELP = """Train a policy and test it on unseen inputs, next to the heuristics.

Each run writes a run folder (config, metrics, evaluations, checkpoints, plots).
-H (--help-verbose) describes every option; docs/CONFIG.md, the defaults.

examples:
    python train.py --env load_balance_2 --baseline group --num-seeds 3
    python train.py --save-config my.json --baseline meta  # write it, exit
    python train.py --config my.json --seed 7              # run it, changed
    python train.py --resume runs/load_balance-a2c-...     # continue a run
    python train.py --baseline meta --compare state        # two baselines
    python train.py --preset abr --num-seeds 3             # tuned settings
"""


def description() -> str:
    """--help's text above the options: what train.py does, examples and the presets."""
    from idb_jax.presets import PRESETS

    listed = []
    for name, p in PRESETS.items():
        listed += textwrap.wrap(
            p.description, 78, initial_indent=f"    {name:20s} ", subsequent_indent=" " * 25
        )
    return HELP + "\npresets (--preset NAME; idb_jax/presets.py):\n" + "\n".join(listed) + "\n"


def parse(argv: list[str]) -> tuple[TrainConfig, RunOptions]:
    """Flags over a config file (or a resumed run's config) over the defaults; checks that
    the flags of a resume change nothing but ``RESUME_MAY_CHANGE`` (unless
    --allow-config-change)."""
    from idb_jax.resume import RESUME_MAY_CHANGE, config_changes, describe_changes

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path)
    pre.add_argument("--resume", type=Path)
    pre.add_argument("--preset")
    known, _ = pre.parse_known_args(argv)
    if known.resume is not None and not known.resume.is_dir():
        what = "it is not a folder" if known.resume.exists() else "that folder does not exist"
        raise FileNotFoundError(
            f"cannot resume {known.resume}: {what} (--resume takes a run folder, which "
            f"train.py prints when it starts one)"
        )
    base = TrainConfig()
    if known.preset is not None and known.config is not None:
        raise ValueError(
            "--preset and --config both give a whole starting config; give one (a config "
            "file saved from a preset records it: python train.py --preset NAME --save-config F)"
        )
    if known.resume is not None:
        config = known.resume / "config.json"
        if not config.is_file():
            raise FileNotFoundError(f"cannot resume {known.resume}: it has no config.json")
        base = TrainConfig.load(config)
    elif known.config is not None:
        base = TrainConfig.load(known.config)
    elif known.preset is not None:
        base = from_preset(known.preset)  # a ValueError names the presets
    command, parts = command_class()
    printed = io.StringIO()
    try:  # tyro's errors come out as one line, like every other error of train.py
        with contextlib.redirect_stderr(printed):
            cmd = tyro.cli(
                command,
                prog="train.py",
                args=argv,
                default=_command_default(base),
                description=description(),
                compact_help=True,  # one line an option; -H (--help-verbose): their help too
            )
    except SystemExit as e:
        if e.code in (0, None):  # --help
            sys.stderr.write(printed.getvalue())
            raise
        raise UsageError(one_line_error(printed.getvalue())) from None
    sys.stderr.write(printed.getvalue())  # warnings, if any
    values = {n: getattr(getattr(cmd, a), n) for a, (_, names) in parts.items() for n in names}
    run_names = parts["run"][1]
    run = RunOptions(**{n: values.pop(n) for n in run_names})
    cfg = TrainConfig(**values)  # a ValueError names the field and what it allows
    if run.resume is not None:
        changed = config_changes(base.to_dict(), cfg)
        if changed and not run.allow_config_change:
            flags = ", ".join("--" + k.replace("_", "-") for k in RESUME_MAY_CHANGE)
            raise ValueError(
                f"--resume continues {run.resume} with its own config; only {flags} may "
                f"change, but these differ: {describe_changes(changed)} (pass "
                f"--allow-config-change to continue with them anyway, recorded in the run "
                f"folder)"
            )
        if run.config is not None or run.run_dir is not None or run.sweep:
            raise ValueError(
                "--resume takes the run's folder, config and sweep; drop --config, --run-dir "
                "and --sweep"
            )
    if run.allow_config_change and run.resume is None:
        raise ValueError("--allow-config-change applies to --resume only")
    if run.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {run.checkpoint_every}")
    if run.test_trace_sample and run.test_trace_dir is None:
        raise ValueError(
            "--test-trace-sample applies to --test-trace-dir (the held-out Norway traces are "
            "sampled already; env_kwargs test_sessions='per_trace' tests each once instead)"
        )
    if run.train_trace_weight and not run.train_trace_dir:
        raise ValueError("--train-trace-weight needs --train-trace-dir (one weight a folder)")
    if run.train_trace_dir:
        if cfg.env != "abr":
            raise ValueError(f"--train-trace-dir is for --env abr (traces), not {cfg.env}")
        if run.resume is not None:
            raise ValueError("--train-trace-dir with --resume would change the run's inputs")
        if run.train_trace_weight and len(run.train_trace_weight) != len(run.train_trace_dir):
            raise ValueError(
                f"give one --train-trace-weight for each --train-trace-dir, in order: got "
                f"{len(run.train_trace_weight)} weights for {len(run.train_trace_dir)} folders"
            )
        for folder in run.train_trace_dir:
            if not folder.is_dir():
                raise ValueError(f"--train-trace-dir {folder}: no such folder")
        env_kwargs = {
            **{k: v for k, v in cfg.env_kwargs.items() if k != "train_trace_weights"},
            "train_trace_dirs": [str(folder.resolve()) for folder in run.train_trace_dir],
        }
        if run.train_trace_weight:
            env_kwargs["train_trace_weights"] = list(run.train_trace_weight)
        cfg = cfg.replace(env_kwargs=env_kwargs)
    if run.test_trace_dir is not None:
        if cfg.env != "abr":
            raise ValueError(f"--test-trace-dir is for --env abr (traces), not {cfg.env}")
        if not run.test_trace_dir.is_dir():
            raise ValueError(f"--test-trace-dir {run.test_trace_dir}: no such folder")
        if run.resume is not None:
            raise ValueError("--test-trace-dir with --resume would change the run's test set")
        # resolved: a resume from another working directory must test on the same folder
        env_kwargs = {
            **cfg.env_kwargs,
            "test_trace_dir": str(run.test_trace_dir.resolve()),
            "test_sessions": "sample" if run.test_trace_sample else "per_trace",
        }
        cfg = cfg.replace(env_kwargs=env_kwargs)
    return cfg, run
