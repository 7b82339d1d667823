"""Every function in sim/ is small enough to read: at most MAX_LINES lines (decorators to the
last line, docstring included) and MAX_PARAMETERS parameters (self/cls not counted, *args and
**kwargs one each). Exceptions are listed here with the reason; there are none today."""

import ast
from pathlib import Path

MAX_LINES = 80
MAX_PARAMETERS = 8
ALLOWED: dict[str, str] = {}  # "module.py:function" -> why it may be longer or take more

SIM = Path(__file__).resolve().parent.parent / "sim"


def _functions():
    for path in sorted(SIM.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                yield path.name, node


def _size(node: ast.FunctionDef | ast.AsyncFunctionDef) -> tuple[int, int]:
    a = node.args
    params = [*a.posonlyargs, *a.args, *a.kwonlyargs]
    n = len(params) + (a.vararg is not None) + (a.kwarg is not None)
    if params and params[0].arg in ("self", "cls"):
        n -= 1
    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
    assert node.end_lineno is not None
    return node.end_lineno - first + 1, n


def test_the_walk_sees_the_kernel_and_counts_as_documented():
    sizes = {f"{m}:{f.name}": _size(f) for m, f in _functions()}
    assert "kernel.py:_control" in sizes and "pid.py:pid_step" in sizes
    tree = ast.parse("@dec\ndef f(self, a, *b, c, **d):\n    '''doc'''\n    return 1\n")
    fn = tree.body[0]
    assert isinstance(fn, ast.FunctionDef)
    assert _size(fn) == (4, 4)


def test_no_function_in_sim_is_over_80_lines_or_8_parameters():
    too_big = []
    for module, fn in _functions():
        lines, params = _size(fn)
        name = f"{module}:{fn.name}"
        if (lines > MAX_LINES or params > MAX_PARAMETERS) and name not in ALLOWED:
            too_big.append(f"{name} (line {fn.lineno}): {lines} lines, {params} parameters")
    assert not too_big, "split these, or list them in ALLOWED with a reason:\n" + "\n".join(too_big)


def test_every_exception_is_still_needed():
    sizes = {f"{m}:{f.name}": _size(f) for m, f in _functions()}
    stale = [name for name in ALLOWED
             if name not in sizes or (sizes[name][0] <= MAX_LINES
                                      and sizes[name][1] <= MAX_PARAMETERS)]  # fmt: skip
    assert not stale, f"no longer needed in ALLOWED: {stale}"
