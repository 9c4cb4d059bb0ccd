"""The ``seqampc`` command (README "Command line" lists every command with its main options).

    seqampc [--module MOD ...] COMMAND ...   import user modules that register systems first (or $SEQAMPC_MODULES)
    seqampc systems                         list systems, their sizes and config fields
    seqampc design --system NAME            compute (or load), verify and print the robust design
    seqampc solve  --system NAME            a few closed-loop steps of the robust NMPC expert
    seqampc run                             the main job on a small default: design + closed loop for every system
    seqampc generate --system NAME --samples M --out DIR   a verified, resumable dataset of expert solutions
    seqampc inspect DIR                     size, config, acceptance, solve times; re-verifies samples (a run or
                                            evaluation folder: the design and datasets it was made from)
    seqampc augment --data DIR --out DIR2 [--copies K --tube-scale S --stages 0|all]   tube-guided augmentation
    seqampc train --data DIR [--data DIR2] --val DIR --policy mlp|rnn --out RUN   train AMPC / Seq-AMPC
    seqampc aggregate --run RUN --data D --val V --out DIR [--rounds K]   DAgger: label visited states, retrain
    seqampc evaluate --run RUN --data TEST --out EVAL   open/closed-loop studies -> metrics.json + figures
    seqampc report EVAL... --out REPORT.md   the paper's tables side by side with its numbers
    seqampc study --preset demo|ci|full --out DIR   the whole study (resumable)
    seqampc demo                            the README's run command: the demo study on the kinematic vehicle

Config overrides (design, solve, generate): ``--set FIELD=VALUE`` (repeatable). VALUE is parsed by the type of
the system dataclass's field (:func:`seqampc.utils.config.parse_field`: ``v_max=2`` is the float ``2.0``,
tuples as literals such as ``(0.0, 1.0)``, ``none`` for optional fields; never ``eval``); unknown fields,
unparsable values, NaN and inf are refused with the field's name. ``--preset paper`` selects the paper's literal
sampling times and horizons. User mistakes print one line ``error: ...`` and exit with status 2.
"""

# One module per command group; this package is the entry point (``seqampc = "seqampc.cli:main"``) and keeps the
# names other code and the tests import from ``seqampc.cli`` (re-exported, hence the noqa).
from seqampc.cli.app import build_parser, main
from seqampc.cli.common import (  # noqa: F401
    DEFAULT_CHUNK_SIZE,
    _design,
    _int_arg,
    _parse_sets,
    _positive_int,
    _sample_start,
    _system,
    load_user_modules,
)
from seqampc.cli.datasets import (  # noqa: F401
    AUGMENT_FIELDS,
    BUDGET_CONFIG,
    BUDGET_FIELDS,
    EXPERT_CONFIG,
    EXPERT_FIELDS,
    _attempt_budget,
    _expert_config,
    cmd_augment,
    cmd_generate,
    cmd_inspect,
)
from seqampc.cli.expert import (  # noqa: F401
    HEADER,
    _summary_row,
    _target_unit,
    cmd_design,
    cmd_run,
    cmd_solve,
    cmd_systems,
)

__all__ = ["build_parser", "main"]
