"""The package's import layers, checked on the source (AST; no import-linter needed).

- No algorithm reads the phantom's truth: only ``servct_reg.demo``, the
  ``phantom`` command and the phantom package itself import ``servct_reg.phantom``.
- Commands only parse arguments and call the library: ``servct_reg.commands``
  imports the standard library and ``servct_reg`` (never numpy, OpenCV, ...,
  which the library imports when it is called), and never the CLI itself.
- No private name (leading underscore) crosses a module boundary, neither as
  ``from .x import _y`` nor as ``x._y`` on an imported project module.
- The calibration-object check (the top-level ``calibration_check`` package)
  uses the library, never the reverse. Inside it, only its phantom package and its
  command line (the ``phantom`` and ``demo`` commands) import a phantom (its own or
  ``servct_reg``'s), and no private name of either package crosses a module.

The checker runs on a source tree, so the tests below prove on synthetic
trees that each rule fails when someone adds such an import.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

PACKAGE = "servct_reg"
ROOT = Path(__file__).resolve().parents[1]

#: Modules (and packages, with everything under them) allowed to import the phantom.
PHANTOM_USERS = ("servct_reg.demo", "servct_reg.commands.phantom", "servct_reg.phantom")
PHANTOM = "servct_reg.phantom"
COMMANDS = "servct_reg.commands"
FORBIDDEN_FOR_COMMANDS = ("servct_reg.cli",)
OUTSIDE_PACKAGES = ("calibration_check",)  # built on the library; never imported by it


_MODULE_PATH = re.compile(r"\.*[A-Za-z_]\w*(\.\w+)*")


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, level: int, module: str | None) -> str:
    """Absolute name of a (possibly relative) ``from`` import's module."""
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not is_package:
        base.pop()
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


class _Imports(ast.NodeVisitor):
    """Every import of a module: (line, absolute module, names imported or None, inside a function)."""

    def __init__(self, importer: str, is_package: bool):
        self.importer, self.is_package = importer, is_package
        self.found: list[tuple[int, str, list[str] | None, bool]] = []
        self.bound: dict[str, str] = {}  # local name -> project module it is bound to
        self.attributes: list[tuple[int, str, str]] = []  # (line, local name, attribute)
        self.depth = 0
        self.seen: set[int] = set()  # string constants already taken as an import_module argument

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node):
        for alias in node.names:
            self.found.append((node.lineno, alias.name, None, self.depth > 0))
            if _within(alias.name, PACKAGE):
                if alias.asname:
                    self.bound[alias.asname] = alias.name
                else:
                    self.bound[alias.name.split(".")[0]] = alias.name.split(".")[0]

    def visit_ImportFrom(self, node):
        module = _resolve(self.importer, self.is_package, node.level, node.module)
        names = [a.name for a in node.names]
        self.found.append((node.lineno, module, names, self.depth > 0))
        if _within(module, PACKAGE):
            for alias in node.names:
                # ``from . import frames`` binds a module; ``from .x import f`` a name that may be one.
                self.bound[alias.asname or alias.name] = f"{module}.{alias.name}"

    def visit_Call(self, node):
        # importlib.import_module("servct_reg.phantom") / import_module(".x", package) / __import__("x")
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        args = node.args
        if name in ("import_module", "__import__") and args and isinstance(args[0], ast.Constant) \
                and isinstance(args[0].value, str):
            target = args[0].value
            if target.startswith("."):
                anchor = args[1].value if len(args) > 1 and isinstance(args[1], ast.Constant) else self.importer
                level = len(target) - len(target.lstrip("."))
                target = _resolve(str(anchor), True, level, target.lstrip(".") or None)
            self.found.append((node.lineno, target, None, self.depth > 0))
            self.seen.add(id(args[0]))
        self.generic_visit(node)

    def visit_Constant(self, node):
        # A module named in a table for lazy imports ({"name": "servct_reg.phantom.truth"}).
        if isinstance(node.value, str) and id(node) not in self.seen and _MODULE_PATH.fullmatch(node.value):
            level = len(node.value) - len(node.value.lstrip("."))
            target = _resolve(self.importer, True, level, node.value.lstrip(".")) if level else node.value
            if _within(target, PHANTOM) or any(_within(target, o) for o in OUTSIDE_PACKAGES):
                self.found.append((node.lineno, target, None, self.depth > 0))

    def visit_Attribute(self, node):
        if isinstance(node.value, ast.Name):
            self.attributes.append((node.lineno, node.value.id, node.attr))
        self.generic_visit(node)


def check_source(source: str, module: str, is_package: bool, label: str, package_dir: Path) -> list[str]:
    """Layer violations of one module's source, as "file:line: message" strings."""
    visitor = _Imports(module, is_package)
    visitor.visit(ast.parse(source, label))
    out = []
    stdlib = set(sys.stdlib_module_names)
    for line, target, names, in_function in visitor.found:
        where = f"{label}:{line}"
        targets = [target] if names is None else [target] + [f"{target}.{n}" for n in names]
        # (a) the phantom's truth stays out of the algorithms
        if any(_within(t, PHANTOM) for t in targets) and not any(_within(module, m) for m in PHANTOM_USERS):
            out.append(f"{where}: imports the phantom ({target}); only {', '.join(PHANTOM_USERS)} may")
        # (d) the calibration-object check is built on the library, not the reverse
        for outside in OUTSIDE_PACKAGES:
            if _within(target, outside):
                out.append(f"{where}: imports {target}, which is built on {PACKAGE}")
        # (b) commands parse arguments and call the library
        if _within(module, COMMANDS) and target != "__future__":
            top = target.split(".")[0]
            if top != PACKAGE and top not in stdlib:
                scope = "in a function" if in_function else "at module top"
                out.append(f"{where}: a command imports {target} ({scope}); commands call {PACKAGE} only")
            if any(_within(t, f) for t in targets for f in FORBIDDEN_FOR_COMMANDS):
                out.append(f"{where}: a command imports {target}")
        # (c) private names stay in their module
        if names is not None and _within(target, PACKAGE):
            for n in names:
                if _is_private(n) and not _is_private_sibling_module(target, n, module, package_dir):
                    out.append(f"{where}: imports the private name {n} from {target}")
    for line, local, attr in visitor.attributes:
        if local in visitor.bound and _is_private(attr):
            out.append(f"{label}:{line}: uses the private name {attr} of {visitor.bound[local]}")
    return out


def _is_private_sibling_module(package: str, name: str, importer: str, package_dir: Path) -> bool:
    """``from . import _helpers`` inside the same package: a private module of that package, not a name."""
    rel = Path(*package.split(".")[1:], name)
    is_module = (package_dir / rel).with_suffix(".py").is_file() or (package_dir / rel / "__init__.py").is_file()
    return is_module and _within(importer, package)


def check_tree(root: Path) -> list[str]:
    """Layer violations of every module of the ``servct_reg`` package under ``root``."""
    package_dir = root / PACKAGE
    out = []
    for path in sorted(package_dir.rglob("*.py")):
        out += check_source(path.read_text(encoding="utf-8"), module_name(path, root), path.name == "__init__.py",
                            str(path.relative_to(root)), package_dir)
    return out


def test_the_package_keeps_its_layers():
    violations = check_tree(ROOT)
    assert not violations, "layer violations:\n" + "\n".join(violations)


CHECK_PACKAGE = "calibration_check"
CHECK_PHANTOM = "calibration_check.phantom"
#: Modules of the calibration check allowed to import a phantom (its own or servct_reg's).
CHECK_PHANTOM_USERS = ("calibration_check.phantom", "calibration_check.cli")


def check_outside_source(source: str, module: str, is_package: bool, label: str, root: Path) -> list[str]:
    """Layer violations of one ``calibration_check`` module, as "file:line: message" strings."""
    visitor = _Imports(module, is_package)
    visitor.visit(ast.parse(source, label))
    out = []
    for line, target, names, _ in visitor.found:
        where = f"{label}:{line}"
        targets = [target] if names is None else [target] + [f"{target}.{n}" for n in names]
        # the phantoms' truth stays out of the check's algorithms
        if any(_within(t, PHANTOM) or _within(t, CHECK_PHANTOM) for t in targets) \
                and not any(_within(module, m) for m in CHECK_PHANTOM_USERS):
            out.append(f"{where}: imports a phantom ({target}); only {', '.join(CHECK_PHANTOM_USERS)} may")
        # private names stay in their module, the library's and the check's own
        top = target.split(".")[0]
        if names is not None and top in (PACKAGE, CHECK_PACKAGE):
            for n in names:
                if _is_private(n) and not _is_private_sibling_module(target, n, module, root / top):
                    out.append(f"{where}: imports the private name {n} from {target}")
    for line, local, attr in visitor.attributes:
        if local in visitor.bound and _is_private(attr):
            out.append(f"{label}:{line}: uses the private name {attr} of {visitor.bound[local]}")
    return out


def check_outside_tree(root: Path) -> list[str]:
    """Layer violations of every module of ``calibration_check`` under ``root``."""
    out = []
    for path in sorted((root / CHECK_PACKAGE).rglob("*.py")):
        out += check_outside_source(path.read_text(encoding="utf-8"), module_name(path, root),
                                    path.name == "__init__.py", str(path.relative_to(root)), root)
    return out


def test_the_calibration_check_keeps_its_layers():
    violations = check_outside_tree(ROOT)
    assert not violations, "layer violations:\n" + "\n".join(violations)


CHECK_ALLOWED = {
    "calibration_check/__init__.py": "",
    "calibration_check/phantom/__init__.py": "from .generate import generate_check_phantom\n",
    "calibration_check/phantom/generate.py": "from servct_reg.phantom.generate import phantom_rig\n"
                                             "from ..object import Bead\nfrom . import _helpers\n",
    "calibration_check/cli.py": "def demo():\n    from .phantom import load_check_truth\n",
    "calibration_check/run.py": "from servct_reg.outputs import atomic_dir\nfrom servct_reg import frames\n"
                                "x = frames.apply\n",
}


@pytest.mark.parametrize(
    "path, source, expected",
    [
        ("calibration_check/run.py", "from .phantom.truth import load_check_truth\n", "imports a phantom"),
        ("calibration_check/report.py", "def f():\n    from calibration_check import phantom\n",
         "imports a phantom"),
        ("calibration_check/landmarks.py", "from servct_reg.phantom import truth\n", "imports a phantom"),
        ("calibration_check/endoscope_check.py", "from servct_reg.calibration.corners import _grid_symmetries\n",
         "private name _grid_symmetries from servct_reg.calibration.corners"),
        ("calibration_check/run.py", "from servct_reg import frames\nx = frames._check\n",
         "uses the private name _check of servct_reg.frames"),
        ("calibration_check/report.py", "from .photo_points import _sample\n",
         "private name _sample from calibration_check.photo_points"),
    ],
)
def test_check_layer_checker(tmp_path, path, source, expected):
    for rel, text in {"servct_reg/__init__.py": "", **CHECK_ALLOWED}.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    (tmp_path / "calibration_check" / "phantom" / "_helpers.py").write_text("")
    assert check_outside_tree(tmp_path) == []
    (tmp_path / path).write_text(source)
    found = check_outside_tree(tmp_path)
    assert len(found) == 1 and expected in found[0] and found[0].startswith(path), found


# -- the checker itself, on synthetic trees -------------------------------------


def _tree(tmp_path, files: dict[str, str]) -> list[str]:
    for rel, text in {"servct_reg/__init__.py": "", "servct_reg/ct/__init__.py": "",
                      "servct_reg/commands/__init__.py": "", "servct_reg/phantom/__init__.py": "", **files}.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return check_tree(tmp_path)


ALLOWED = {
    "servct_reg/demo.py": "from .phantom.generate import generate_phantom\nfrom . import phantom\n",
    "servct_reg/commands/phantom.py": "import argparse\nfrom ..phantom.generate import PRESETS\n",
    "servct_reg/commands/build.py": "import logging\nfrom ..pipeline import build_dataset\n"
                                    "def run(args):\n    from .. import markups\n    return markups.read_marks\n",
    "servct_reg/phantom/imaging.py": "import numpy as np\nfrom .optics import side_index\n"
                                     "from ..reference import Occlusion\n",
    "servct_reg/ct/surface.py": "import numpy as np\nfrom .segment import bounding_box\n"
                                "from . import io\nx = io.read_ct\n",
    "servct_reg/ct/segment.py": "def _private(): pass\ndef bounding_box(): return _private()\n",
    "servct_reg/commands/_common.py": "def _x(): pass\n",
    "servct_reg/commands/segment.py": "from . import _common\nfrom .._version import __version__\n",
}


def test_checker_accepts_the_allowed_imports(tmp_path):
    assert _tree(tmp_path, ALLOWED) == []


@pytest.mark.parametrize(
    "path, source, expected",
    [
        # (a) the phantom, absolute, relative, as a package attribute, or by name at run time
        ("servct_reg/pipeline.py", "from .phantom.truth import load_truth\n", "imports the phantom"),
        ("servct_reg/align/consensus.py", "from ..phantom import scoring\n", "imports the phantom"),
        ("servct_reg/evaluate.py", "from . import phantom\n", "imports the phantom"),
        ("servct_reg/evaluate.py", "import servct_reg.phantom.truth as t\n", "imports the phantom"),
        ("servct_reg/evaluate.py", "def f():\n    from servct_reg.phantom import truth\n", "imports the phantom"),
        ("servct_reg/__init__.py", "import importlib\nm = importlib.import_module('servct_reg.phantom')\n",
         "imports the phantom"),
        ("servct_reg/__init__.py", "import importlib\nm = importlib.import_module('.phantom.truth', __name__)\n",
         "imports the phantom"),
        ("servct_reg/__init__.py", "_LAZY = {'generate_phantom': 'servct_reg.phantom.generate'}\n",
         "imports the phantom"),
        ("servct_reg/__init__.py", "_LAZY = {'load_truth': '.phantom.truth'}\n", "imports the phantom"),
        ("servct_reg/commands/demo.py", "from ..phantom.generate import generate_phantom\n", "imports the phantom"),
        # (b) commands: no third-party module, at the top or in a function; not the CLI
        ("servct_reg/commands/rectify.py", "import cv2\n", "a command imports cv2 (at module top)"),
        ("servct_reg/commands/rectify.py", "import numpy as np\n", "a command imports numpy"),
        ("servct_reg/commands/segment.py", "def run(a):\n    import SimpleITK as sitk\n",
         "a command imports SimpleITK (in a function)"),
        ("servct_reg/commands/build.py", "from open3d import geometry\n", "a command imports open3d"),
        ("servct_reg/commands/build.py", "from ..cli import main\n", "a command imports servct_reg.cli"),
        # (c) private names across modules
        ("servct_reg/ct/surface.py", "from .segment import _bbox\n", "private name _bbox from servct_reg.ct.segment"),
        ("servct_reg/calibration/calibrate.py", "from .result import _fmt_vec\n", "private name _fmt_vec"),
        ("servct_reg/phantom/scoring.py", "from .optics import _UNDISTORT_CRITERIA\n", "_UNDISTORT_CRITERIA"),
        ("servct_reg/phantom/imaging.py", "from . import optics\ni = optics._side_index('left')\n",
         "uses the private name _side_index of servct_reg.phantom.optics"),
        ("servct_reg/ct/surface.py", "import servct_reg.ct.segment as seg\nb = seg._bbox\n", "private name _bbox"),
        ("servct_reg/ct/surface.py", "from servct_reg.ct import segment\nb = segment._bbox\n", "private name _bbox"),
        # (d) the calibration-object check is never imported by the library
        ("servct_reg/pipeline.py", "import calibration_check\n", "imports calibration_check"),
        ("servct_reg/calibration/calibrate.py", "from calibration_check.report import x\n", "calibration_check.report"),
    ],
)
def test_checker_fails_on_a_forbidden_import(tmp_path, path, source, expected):
    found = _tree(tmp_path, {**ALLOWED, path: source})
    assert len(found) == 1 and expected in found[0] and found[0].startswith(path), found


def test_checker_ignores_private_names_of_other_libraries_and_within_a_module(tmp_path):
    files = {"servct_reg/ct/io.py": "import numpy as np\nfrom os import _exit\nx = np._NoValue\n"
                                    "def _h(): pass\ny = _h()\n"}
    assert _tree(tmp_path, {**ALLOWED, **files}) == []
