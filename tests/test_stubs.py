"""The type stub python/rfswarm/_core.pyi against the compiled module rfswarm._core.

The stub is written by hand, so nothing but this test keeps it in step with the bindings. It is
parsed with ``ast`` (never imported) and compared with what the module exposes at run time:

- the public names: every public name of the module is declared in the stub, and the stub declares
  nothing the module lacks;
- functions, class constructors and methods: the parameter names in order, their kinds (positional
  only, positional or keyword, keyword only, ``*args``, ``**kwargs``), which ones have a default,
  and the default's value where both sides spell it out, against ``inspect.signature`` of the
  compiled object (pyo3 gives every binding a ``__text_signature__``);
- classes: the same public members (methods, and attributes or properties), each of the same kind,
  and, for the exception classes, the same base classes;
- attributes, on instances of the classes that are cheap to build: an attribute that refuses
  assignment is a ``@property`` (without a setter) in the stub, one that takes it is not.

Every mismatch is collected, so one failure lists all of them.
"""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import numpy as np
import pytest

import rfswarm._core as core

STUB = Path(__file__).resolve().parents[1] / "python" / "rfswarm" / "_core.pyi"

# attributes every extension module has; they are not part of the module's interface
MODULE_DUNDERS = {
    "__all__",
    "__builtins__",
    "__cached__",
    "__doc__",
    "__file__",
    "__loader__",
    "__name__",
    "__package__",
    "__path__",
    "__spec__",
}

_KINDS = {
    "posonly": inspect.Parameter.POSITIONAL_ONLY,
    "plain": inspect.Parameter.POSITIONAL_OR_KEYWORD,
    "vararg": inspect.Parameter.VAR_POSITIONAL,
    "kwonly": inspect.Parameter.KEYWORD_ONLY,
    "kwarg": inspect.Parameter.VAR_KEYWORD,
}

_NO_DEFAULT = object()  # a parameter without a default
_UNSPELLED = object()  # a default written as ``...`` (or an expression that is not a literal)


def is_public(name: str) -> bool:
    """Not ``_private``; dunders such as ``__version__`` are public."""
    return not name.startswith("_") or (name.startswith("__") and name.endswith("__"))


# ----------------------------------------------------------------------------------------------
# the stub, from its syntax tree
# ----------------------------------------------------------------------------------------------


def _default_value(node):
    if node is None:
        return _NO_DEFAULT
    if isinstance(node, ast.Constant) and node.value is Ellipsis:
        return _UNSPELLED
    try:
        return ast.literal_eval(node)
    except ValueError:
        return _UNSPELLED


def stub_parameters(fn: ast.FunctionDef) -> list[tuple[str, inspect._ParameterKind, object]]:
    """``(name, kind, default)`` of each parameter of a stub function, in order."""
    a = fn.args
    positional = [(p, "posonly") for p in a.posonlyargs] + [(p, "plain") for p in a.args]
    defaults = [None] * (len(positional) - len(a.defaults)) + list(a.defaults)
    out = [(p.arg, _KINDS[kind], _default_value(d)) for (p, kind), d in zip(positional, defaults)]
    if a.vararg is not None:
        out.append((a.vararg.arg, _KINDS["vararg"], _NO_DEFAULT))
    out += [
        (p.arg, _KINDS["kwonly"], _default_value(d)) for p, d in zip(a.kwonlyargs, a.kw_defaults)
    ]
    if a.kwarg is not None:
        out.append((a.kwarg.arg, _KINDS["kwarg"], _NO_DEFAULT))
    return out


def _decorator_names(fn):
    return {
        d.id if isinstance(d, ast.Name) else getattr(d, "attr", None) for d in fn.decorator_list
    }


def _assigned_names(node):
    if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
        return [node.target.id]
    if isinstance(node, ast.Assign):
        return [t.id for t in node.targets if isinstance(t, ast.Name)]
    return []


def parse_stub(path: Path = STUB):
    """``{name: node}`` of the stub's top-level declarations (imports left out), and for each
    class ``{member: (kind, FunctionDef or None, writable)}``: ``("method", def, False)``, or
    ``("attribute", None, True)`` for an annotated name, ``("attribute", def, has a setter)`` for a
    ``@property``. A name declared twice (``@overload``) is an error: this test does not compare
    overloads."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    top, classes, problems = {}, {}, []

    def declare(table, name, value, where):
        if name in table:
            problems.append(f"{where}{name}: declared more than once in the stub")
        table[name] = value

    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom, ast.Expr)):
            continue
        if isinstance(node, ast.FunctionDef):
            declare(top, node.name, node, "")
        elif isinstance(node, ast.ClassDef):
            declare(top, node.name, node, "")
            members = {}
            for item in node.body:
                if isinstance(item, ast.FunctionDef):
                    decorators = _decorator_names(item)
                    if "setter" in decorators and members.get(item.name, ("",))[0] == "attribute":
                        members[item.name] = ("attribute", members[item.name][1], True)
                    elif "property" in decorators:
                        declare(members, item.name, ("attribute", item, False), f"{node.name}.")
                    else:
                        declare(members, item.name, ("method", item, False), f"{node.name}.")
                else:
                    for name in _assigned_names(item):
                        declare(members, name, ("attribute", None, True), f"{node.name}.")
            classes[node.name] = members
        else:
            names = _assigned_names(node)
            if not names:
                problems.append(
                    f"line {node.lineno}: a {type(node).__name__} this test does not read"
                )
            for name in names:
                declare(top, name, node, "")
    return top, classes, problems


# ----------------------------------------------------------------------------------------------
# comparisons
# ----------------------------------------------------------------------------------------------


def _describe(params):
    parts = []
    for name, kind, default in params:
        prefix = {_KINDS["vararg"]: "*", _KINDS["kwarg"]: "**"}.get(kind, "")
        suffix = (
            "" if default is _NO_DEFAULT else "=..." if default is _UNSPELLED else f"={default!r}"
        )
        tag = {_KINDS["posonly"]: " (positional-only)", _KINDS["kwonly"]: " (keyword-only)"}.get(
            kind, ""
        )
        parts.append(f"{prefix}{name}{suffix}{tag}")
    return "(" + ", ".join(parts) + ")"


def runtime_parameters(obj, drop_self: bool):
    sig = inspect.signature(obj)
    params = list(sig.parameters.values())
    if drop_self:
        params = params[1:]
    out = []
    for p in params:
        if p.default is inspect.Parameter.empty:
            default = _NO_DEFAULT
        elif p.default is Ellipsis:
            default = _UNSPELLED
        else:
            default = p.default
        out.append((p.name, p.kind, default))
    return out


def compare_parameters(
    where: str, stub_fn: ast.FunctionDef, obj, stub_self: bool, runtime_self: bool
) -> list[str]:
    """Mismatches between a stub function and the compiled object. ``stub_self`` / ``runtime_self``:
    the first parameter (``self``) is left out of that side (a method's stub and its compiled
    descriptor both have one; a class's signature, compared with the stub's ``__init__``, has
    none)."""
    try:
        rt = runtime_parameters(obj, drop_self=runtime_self)
    except (TypeError, ValueError) as e:
        return [f"{where}: the compiled object has no signature ({e})"]
    st = stub_parameters(stub_fn)
    if stub_self:
        if not st or st[0][0] != "self":
            return [f"{where}: the stub's first parameter is not self: {_describe(st)}"]
        st = st[1:]
    problems = []
    if [(n, k) for n, k, _ in st] != [(n, k) for n, k, _ in rt] or [
        d is _NO_DEFAULT for *_, d in st
    ] != [d is _NO_DEFAULT for *_, d in rt]:
        problems.append(f"{where}: stub {_describe(st)} != compiled {_describe(rt)}")
    else:
        for (name, _, ds), (_, _, dr) in zip(st, rt):
            spelled = ds not in (_UNSPELLED, _NO_DEFAULT) and dr is not _UNSPELLED
            if spelled and (type(ds) is not type(dr) or ds != dr):
                problems.append(f"{where}: default of {name}: stub {ds!r} != compiled {dr!r}")
    return problems


def _runtime_member_kind(value):
    if isinstance(value, (staticmethod, classmethod)):
        return "method"
    if inspect.isdatadescriptor(value):  # pyo3 getters (getset_descriptor), properties
        return "attribute"
    if callable(value):
        return "method"
    return "attribute"


_A = {"method": "a method", "attribute": "an attribute"}


def _base_name(node):
    return node.id if isinstance(node, ast.Name) else ast.unparse(node)


def compare_class(name: str, node: ast.ClassDef, stub_members: dict, cls: type) -> list[str]:
    problems = []
    stub_bases = [_base_name(b) for b in node.bases] or ["object"]
    rt_bases = [b.__name__ for b in cls.__bases__]
    if stub_bases != rt_bases:
        problems.append(f"{name}: stub bases {stub_bases} != compiled bases {rt_bases}")
    if issubclass(cls, BaseException):
        # the exception classes add no members of their own
        extra = sorted(m for m in stub_members if is_public(m))
        if extra:
            problems.append(
                f"{name}: the stub declares members the compiled exception lacks: {extra}"
            )
        return problems

    # the constructor: pyo3 puts #[new]'s signature on the class
    init = stub_members.get("__init__")
    if init is None:
        problems.append(
            f"{name}: the stub declares no __init__ (compiled: {inspect.signature(cls)})"
        )
    else:
        problems += compare_parameters(
            f"{name}.__init__", init[1], cls, stub_self=True, runtime_self=False
        )

    runtime = {m: v for m, v in vars(cls).items() if not m.startswith("_")}
    declared = {m: v for m, v in stub_members.items() if not m.startswith("_")}
    missing = sorted(set(runtime) - set(declared))
    extra = sorted(set(declared) - set(runtime))
    if missing:
        problems.append(f"{name}: compiled members missing from the stub: {missing}")
    if extra:
        problems.append(f"{name}: stub members the compiled class lacks: {extra}")
    for m in sorted(set(runtime) & set(declared)):
        kind, fn, _ = declared[m]
        rkind = _runtime_member_kind(runtime[m])
        if kind != rkind:
            problems.append(
                f"{name}.{m}: declared as {_A[kind]} in the stub, {_A[rkind]} in the compiled class"
            )
        elif kind == "method":
            bound = not isinstance(runtime[m], (staticmethod, classmethod))
            problems += compare_parameters(
                f"{name}.{m}", fn, getattr(cls, m), stub_self=bound, runtime_self=bound
            )
    return problems


# ----------------------------------------------------------------------------------------------
# tests
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stub():
    top, classes, problems = parse_stub()
    assert not problems, "the stub cannot be compared:\n" + "\n".join(problems)
    return top, classes


def runtime_public_names():
    return {n for n in dir(core) if is_public(n) and n not in MODULE_DUNDERS}


def test_stub_and_module_declare_the_same_names(stub):
    top, _ = stub
    declared = {n for n in top if is_public(n)}
    runtime = runtime_public_names()
    missing = sorted(runtime - declared)
    extra = sorted(declared - runtime)
    assert not (missing or extra), (
        f"{STUB.name} is out of step with rfswarm._core:\n"
        f"  in the module, not in the stub: {missing}\n"
        f"  in the stub, not in the module: {extra}"
    )


def test_module_all_lists_every_public_name():
    """``__all__`` names every public attribute of the module, no more (so what
    ``from rfswarm._core import *`` brings is what the stub declares)."""
    assert sorted(core.__all__) == sorted(runtime_public_names())


def test_function_signatures_match(stub):
    top, _ = stub
    problems = []
    for name in sorted(runtime_public_names() & set(top)):
        obj, node = getattr(core, name), top[name]
        if isinstance(obj, type):
            continue
        if callable(obj) != isinstance(node, ast.FunctionDef):
            problems.append(
                f"{name}: {'a function' if callable(obj) else 'not a function'} in the module, "
                f"{'a function' if isinstance(node, ast.FunctionDef) else 'not a function'} in the stub"
            )
        elif callable(obj):
            problems += compare_parameters(name, node, obj, stub_self=False, runtime_self=False)
    assert not problems, f"{STUB.name}: signatures differ from rfswarm._core:\n  " + "\n  ".join(
        problems
    )


def test_classes_match(stub):
    top, classes = stub
    problems = []
    for name in sorted(runtime_public_names() & set(top)):
        obj, node = getattr(core, name), top[name]
        if isinstance(obj, type) != isinstance(node, ast.ClassDef):
            problems.append(f"{name}: a class in only one of the module and the stub")
        elif isinstance(obj, type):
            problems += compare_class(name, node, classes[name], obj)
    assert not problems, f"{STUB.name}: classes differ from rfswarm._core:\n  " + "\n  ".join(
        problems
    )


def _instances():
    """One instance of each class that is cheap to build (the two others, AgentControllerCore
    and FixedPhdCore, need an exported agent package: a decentralized solve)."""
    eye = np.eye(2)
    mix = core.MixtureCore(np.ones(1), np.zeros((1, 2)), eye[None])
    model = core.PhdModelCore(
        eye, eye, eye, eye, 0.9, 0.9, np.ones(1), np.zeros((1, 2)), eye[None], []
    )
    return {
        "MixtureCore": mix,
        "PhdModelCore": model,
        "GmPhdFilterCore": core.GmPhdFilterCore(model, 1e-5, 4.0, 10),
    }


def test_read_only_attributes_are_properties(stub):
    """A plain annotation (``x: int``) tells a type checker that ``obj.x = ...`` is fine; an
    attribute that refuses assignment must be a ``@property`` without a setter, and one that takes
    it must not be."""
    _, classes = stub
    problems = []
    for name, obj in _instances().items():
        for m, (kind, _, writable) in sorted(classes[name].items()):
            if kind != "attribute" or m.startswith("_"):
                continue
            try:
                setattr(obj, m, getattr(obj, m))
                rt_writable = True
            except AttributeError:
                rt_writable = False
            if writable != rt_writable:
                problems.append(
                    f"{name}.{m}: {'writable' if writable else 'read-only'} in the stub, "
                    f"{'writable' if rt_writable else 'read-only'} in the compiled class"
                )
    assert not problems, f"{STUB.name}:\n  " + "\n  ".join(problems)


# ----------------------------------------------------------------------------------------------
# the checker itself: it must see a wrong stub
# ----------------------------------------------------------------------------------------------

_FAKE = """
def f(a, b=None, *, c: int = 3) -> None: ...
class K:
    size: int
    def __init__(self, data) -> None: ...
    def run(self, k, flag=True) -> None: ...
"""


def _problems_with(source: str, tmp_path, fn_obj, cls_obj) -> list[str]:
    path = tmp_path / "fake.pyi"
    path.write_text(source)
    top, classes, problems = parse_stub(path)
    assert not problems
    return compare_parameters(
        "f", top["f"], fn_obj, stub_self=False, runtime_self=False
    ) + compare_class("K", top["K"], classes["K"], cls_obj)


def test_checker_sees_each_kind_of_mismatch(tmp_path):
    """The comparison functions on a small stub and Python stand-ins of compiled objects: equal
    ones pass, and a renamed parameter, a lost default, a positional parameter declared keyword-only,
    a changed default value, a missing method and a property declared as a method each fail."""

    def f(a, b=None, *, c=3):
        pass

    class K:
        def __init__(self, data):
            pass

        def run(self, k, flag=True):
            pass

        size = property(lambda self: 0)

    assert _problems_with(_FAKE, tmp_path, f, K) == []

    def g(a, x=None, *, c=3):  # renamed b -> x
        pass

    def h(a, b, *, c=3):  # no default for b
        pass

    def i(a, b=None, c=3):  # c positional-or-keyword
        pass

    def j(a, b=None, *, c=4):  # another default
        pass

    for other, word in ((g, "x"), (h, "(a, b, c=3"), (i, "c=3)"), (j, "default of c")):
        problems = _problems_with(_FAKE, tmp_path, other, K)
        assert len(problems) == 1 and word in problems[0], problems

    del K.run  # the stub declares run, the class lacks it
    problems = _problems_with(_FAKE, tmp_path, f, K)
    assert problems == ["K: stub members the compiled class lacks: ['run']"], problems

    source = _FAKE.replace("    size: int\n", "    def size(self) -> int: ...\n").replace(
        "    def run(self, k, flag=True) -> None: ...\n", ""
    )
    problems = _problems_with(source, tmp_path, f, K)
    assert problems == [
        "K.size: declared as a method in the stub, an attribute in the compiled class"
    ], problems
