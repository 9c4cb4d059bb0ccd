"""The public API the README documents: every ``from seqampc... import X`` and every ``module.attr`` use of an
imported seqampc module in its python code blocks, every dotted ``seqampc.x.y`` name anywhere in it and every
inline-code ``subpackage.attr`` (``expert.check_sequences``) exists; ``SafeController`` and ``DeployedController``
take ``(filt, propose)`` and say so when given the other order; the stage functions share one progress / log
convention and return one frozen result dataclass each; no function in src/ is over 80 lines without a
``# long:`` reason."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import numpy as np
import pytest

from seqampc.errors import SeqampcError

README = Path(__file__).resolve().parents[1] / "README.md"
_BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
_DOTTED = re.compile(r"(?<![\w/.$-])seqampc(?:\.[A-Za-z_]\w*)+")
_SPAN = re.compile(r"`[^`\n]+`")
_FILE_SUFFIXES = {"py", "json", "md", "csv", "png", "npz", "pt", "zarr", "toml", "txt", "sh", "onnx", "so", "c"}


def _subpackages() -> list[str]:
    import pkgutil

    import seqampc

    return sorted(m.name for m in pkgutil.iter_modules(seqampc.__path__) if m.ispkg)


def _resolve(dotted: str):
    """The object named ``a.b.c``: the longest importable module prefix, then attributes; AttributeError if not."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)  # AttributeError: documented but missing
        return obj
    raise AttributeError(dotted)


def _trees(code: str):
    """The block parsed as a whole, or line by line where a block is pseudo-code (lines that do not parse are
    skipped)."""
    try:
        yield ast.parse(code)
    except SyntaxError:
        for line in code.splitlines():
            try:
                yield ast.parse(line.strip())
            except SyntaxError:
                continue


def _chain(node: ast.Attribute):
    """``(name, [attr, ...])`` of ``name.attr1.attr2`` (None if the chain does not start at a plain name)."""
    attrs = []
    while isinstance(node, ast.Attribute):
        attrs.append(node.attr)
        node = node.value
    return (node.id, attrs[::-1]) if isinstance(node, ast.Name) else None


def documented_names(text: str) -> set[str]:
    """Dotted names the README's python blocks use from seqampc (imports and attributes of imported modules)."""
    names: set[str] = set()
    for code in _BLOCK.findall(text):
        modules: dict[str, str] = {}  # local name -> seqampc module it is bound to in this block
        for tree in _trees(code):
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "seqampc":
                    for a in node.names:
                        full = f"{node.module}.{a.name}"
                        names.add(full)
                        modules[a.asname or a.name] = full
                elif isinstance(node, ast.Import):
                    for a in node.names:
                        if a.name.split(".")[0] == "seqampc":  # import seqampc.x (binds seqampc) / ... as y
                            names.add(a.name)
                            modules[a.asname or "seqampc"] = a.name if a.asname else "seqampc"
            for node in ast.walk(tree):  # a name the block assigns is a variable, not the module
                if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                    modules.pop(node.id, None)
            for node in ast.walk(tree):
                c = _chain(node) if isinstance(node, ast.Attribute) else None
                if c and c[0] in modules:
                    names.add(".".join([modules[c[0]], *c[1]]))
    for m in _DOTTED.finditer(text):
        names.add(m.group(0))
    # inline code in the prose: `expert.check_sequences`, `study.run_study(...)` (a subpackage, then attributes)
    sub = re.compile(r"(?<![\w./$-])(?:" + "|".join(_subpackages()) + r")(?:\.[A-Za-z_]\w*)+")
    for span in _SPAN.findall(_BLOCK.sub("", text)):
        for m in sub.finditer(span):
            if m.group(0).rsplit(".", 1)[1] not in _FILE_SUFFIXES:
                names.add("seqampc." + m.group(0))
    return names


def _documentation() -> str:
    """The README and every page of the documentation site (``docs/``) but the changelog (which names removed
    names on purpose)."""
    pages = sorted(p for p in (README.parent / "docs").rglob("*.md") if p.name != "changelog.md")
    return "\n".join([README.read_text()] + [p.read_text() for p in pages])


def test_documented_names_are_importable():
    names = documented_names(_documentation())
    # the README does document these; if one disappears from it the parser is probably broken
    assert {"seqampc.systems.make", "seqampc.design.get", "seqampc.safety.SafetyFilter",
            "seqampc.deploy.DeployedController", "seqampc.data.open_dataset", "seqampc.policies.load"} <= names
    missing = []
    for name in sorted(names):
        try:
            _resolve(name)
        except AttributeError:
            missing.append(name)
    assert not missing, f"README documents names that do not exist: {missing}"


def test_documented_names_parser_catches_a_missing_name():
    text = ("```python\nfrom seqampc import systems, nosuchmodule\nfrom seqampc.data import open_dataset, Nope\n"
            "s = systems.make('x'); systems.no_such_function(s); x = s.nx\n```\n"
            "```python\nimport seqampc.utils as u\nfrom seqampc import design\ndesign = compute(s)\n"
            "design.K_delta; u.threads.nothing\n```\n"
            "prose names `seqampc.systems.NoSuchClass` and a path ~/.cache/seqampc.stuff, the code spans "
            "`expert.no_such_check(x)`, `s.step`, `design.py` and `expert.RobustNMPC`\n")
    names = documented_names(text)
    assert names == {"seqampc.systems", "seqampc.nosuchmodule", "seqampc.data.open_dataset", "seqampc.data.Nope",
                     "seqampc.systems.make", "seqampc.systems.no_such_function", "seqampc.systems.NoSuchClass",
                     "seqampc.utils", "seqampc.design", "seqampc.utils.threads", "seqampc.utils.threads.nothing",
                     "seqampc.data", "seqampc.expert.no_such_check", "seqampc.expert.RobustNMPC"}
    # not design.K_delta (a variable there), s.step (no module), design.py (a file); seqampc.data: the dotted text
    bad = set()
    for n in names:
        try:
            _resolve(n)
        except AttributeError:
            bad.add(n)
    assert bad == {"seqampc.nosuchmodule", "seqampc.data.Nope", "seqampc.systems.no_such_function",
                   "seqampc.systems.NoSuchClass", "seqampc.utils.threads.nothing", "seqampc.expert.no_such_check"}


def test_controllers_take_filter_then_proposal(get_design):
    import inspect

    from seqampc import deploy, safety, systems

    for cls in (safety.SafeController, deploy.DeployedController):
        assert list(inspect.signature(cls).parameters)[:2] == ["filt", "propose"], cls  # then keywords only
    s = systems.make("kinematic_vehicle")
    f = safety.SafetyFilter(s, get_design("kinematic_vehicle"))

    def propose(x, p):
        return np.zeros((s.N, s.nu))

    ctrl = safety.SafeController(filt=f, propose=propose)  # keywords work too
    assert ctrl.filter is f and ctrl.propose is propose
    with pytest.raises(SeqampcError, match=r"SafeController\(filt, propose\).*SafetyFilter, got function"):
        safety.SafeController(propose, f)
    with pytest.raises(SeqampcError, match=r"DeployedController\(filt, propose\).*CompiledFilter.*got function"):
        deploy.DeployedController(propose, f)


def test_design_logs_messages_through_log(tmp_path):
    """``design.get(log=)`` (like every stage function) sends one-line messages to a callable; a cached design
    sends none."""
    from seqampc import design, systems

    s = systems.make("kinematic_vehicle")
    cfg = design.DesignConfig(n_verify=200, n_grid=8)
    msgs: list[str] = []
    d = design.get(s, cfg, directory=tmp_path, log=msgs.append)
    assert msgs and all(isinstance(m, str) and "\n" not in m and "tube LMI" in m for m in msgs)
    # the kinematic vehicle has no contraction (rho >= 1): the messages name the growth rates tried
    assert d.rho >= 1.0 and any("growth rate" in m for m in msgs)
    again: list[str] = []
    design.get(s, cfg, directory=tmp_path, log=again.append)
    assert again == []
    with pytest.raises(TypeError, match="report"):  # the deprecated keyword is gone (docs/changelog.md)
        design.get(s, cfg, directory=tmp_path, recompute=True, report=print)


def _stage_functions():
    from seqampc import data, design, evaluation, study, training
    from seqampc.evaluation import report

    return {"design.get": design.get, "design.compute_design": design.compute_design, "data.generate": data.generate,
            "training.train": training.train, "evaluation.evaluate": evaluation.evaluate,
            "report.build_report": report.build_report, "study.run_study": study.run_study}


def test_stage_functions_share_one_progress_and_log_convention():
    """Every stage's public function that emits messages takes a keyword-only ``log`` (default None: silent),
    and none keeps another name for it; ``progress`` (a bool) is a keyword where the stage has no config, else
    the config field (TrainConfig.progress, EvalConfig.progress)."""
    import inspect

    from seqampc.evaluation import EvalConfig
    from seqampc.training import TrainConfig

    for name, fn in _stage_functions().items():
        params = inspect.signature(fn).parameters
        assert not {"say", "report", "verbose", "quiet", "callback"} & set(params), name
        if name == "report.build_report":  # writes one file and says nothing
            assert "log" not in params
            continue
        log = params["log"]
        assert log.kind is inspect.Parameter.KEYWORD_ONLY and log.default is None, name
        if name in ("data.generate", "study.run_study"):
            assert params["progress"].kind is inspect.Parameter.KEYWORD_ONLY, name
            assert params["progress"].default is True, name
    assert TrainConfig.progress is True and EvalConfig.progress is True
    # ``progress`` is never a callback: per-step callbacks are on_step (like training's on_epoch_end)
    from seqampc.evaluation import simulate
    from seqampc.expert import RobustNMPC

    for fn in (simulate, RobustNMPC.closed_loop):
        params = inspect.signature(fn).parameters
        assert "progress" not in params and params["on_step"].kind is inspect.Parameter.KEYWORD_ONLY, fn


def test_every_stage_returns_one_frozen_result_dataclass():
    """Each stage's entry point is annotated with one frozen dataclass whose fields are documented; assigning
    a field raises."""
    import dataclasses
    import typing

    from seqampc.data import GenerationSummary
    from seqampc.design import RobustDesign
    from seqampc.evaluation import EvalResult, ReportResult
    from seqampc.study import StudyResult
    from seqampc.training import TrainResult

    want = {"design.get": RobustDesign, "design.compute_design": RobustDesign, "data.generate": GenerationSummary,
            "training.train": TrainResult, "evaluation.evaluate": EvalResult, "report.build_report": ReportResult,
            "study.run_study": StudyResult}
    for name, fn in _stage_functions().items():
        cls = want[name]
        assert typing.get_type_hints(fn)["return"] is cls, name
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen, cls
        assert cls.__doc__ and "return" in cls.__doc__.lower() or cls is RobustDesign, cls
    for cls in (GenerationSummary, TrainResult, EvalResult, ReportResult, StudyResult):
        src = Path(importlib.import_module(cls.__module__).__file__).read_text()
        body = src[src.index(f"class {cls.__name__}"):]
        for f in dataclasses.fields(cls):  # a docstring line right after each field
            assert re.search(rf"\n    {f.name}: [^\n]+\n    \"\"\"", body), (cls.__name__, f.name)
    r = EvalResult(out_dir="e", metrics={"open_loop": {"n": 3}, "closed_loop": {"n": 2}, "figures": {}})
    assert r.open_loop == {"n": 3} and r.closed_loop == {"n": 2} and r.closed_loop_disturbed is None
    assert r.metrics_path == Path("e") / "metrics.json" and r.figures == {}
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.out_dir = "other"
    with pytest.raises(dataclasses.FrozenInstanceError):
        StudyResult(out_dir=Path("s"), report=None, evaluations=(), stages=()).report = Path("r")


LONG = 80
"""Lines (docstring included) above which a function in src/ needs a ``# long: <reason>`` comment."""


def long_functions(root: Path) -> list[str]:
    """``path:line name (n lines)`` of every function over :data:`LONG` lines under ``root`` without a comment
    line starting ``# long:`` right above its ``def`` (or its decorators) or on the ``def`` line."""
    found = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            n = node.end_lineno - node.lineno + 1
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            above = lines[first - 2].strip() if first > 1 else ""
            reason = "# long:" in lines[node.lineno - 1] or above.startswith("# long:")
            if n > LONG and not reason:
                found.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({n} lines)")
    return found


def test_no_long_function_without_a_reason(tmp_path):
    src = Path(__file__).resolve().parents[1] / "src"
    assert long_functions(src) == []
    # the check itself: a long function is found, a commented one and a short one are not
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(LONG))
    (pkg / "m.py").write_text(f"def long_one():\n{body}\n\n# long: one table\ndef kept():\n{body}\n\n"
                              f"def short():\n    return 1\n")
    assert long_functions(pkg) == [f"pkg/m.py:1 long_one ({LONG + 1} lines)"]


def _import_edges(src: Path) -> dict[str, set[str]]:
    """``module -> seqampc modules it imports`` (anywhere in it: at module level and inside functions, the lazy
    on-first-use kind; ``if TYPE_CHECKING:`` blocks and a package's imports of its own submodules left out)."""
    files = {".".join(f.relative_to(src).with_suffix("").parts).removesuffix(".__init__"): f
             for f in src.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, f in files.items():
        pkg = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        out: set[str] = set()
        todo = list(ast.parse(f.read_text()).body)
        while todo:
            node = todo.pop()
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                todo += [c for c in ast.iter_child_nodes(node) if isinstance(c, ast.stmt)]
                continue
            for n in names:
                while n and n not in files:
                    n = n.rpartition(".")[0]
                if n and n != mod and not n.startswith(mod + "."):
                    out.add(n)
        graph[mod] = out
    return graph


def test_import_graph_has_no_circle():
    """No module of seqampc imports a module that imports it back, directly or through others, not even lazily
    inside a function: the import graph is acyclic (stages import only earlier stages and utils)."""
    graph = _import_edges(Path(__file__).resolve().parents[1] / "src")
    assert "seqampc.design.tube" in graph["seqampc.design.robust"]  # the scan sees real edges
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(u: str) -> None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph.get(u, ())):
            assert state.get(v) != 1, "import circle: " + " -> ".join(path[path.index(v):] + [v])
            if v not in state:
                visit(v)
        path.pop()
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
