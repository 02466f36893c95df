"""The code's shape (issue 17): what differs between arms is said by the arms (plant.AbstractManipulator's
spread, parameter and CasADi methods) and by the robots.Robot record's fields, so that no code outside
sfftac_jax/robots/ and sfftac_jax/plant.py branches on the arm's type. Read from the source (ast), no import:
this runs without the optional extras."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCANNED = ("sfftac_jax", "tuning", "benchmarks")
"""The source trees (tests may test types)."""
ARM_CLASSES = {"TwoLinkArm", "URDFArm", "AdamURDFArm"}
OWN_TYPES = (ROOT / "sfftac_jax" / "robots", ROOT / "sfftac_jax" / "plant.py")
"""Where the arms and the robots are defined: they may know their own types."""


def names_in(node: ast.AST) -> set[str]:
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} | {
        n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)
    }


def type_branches(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, what) of every isinstance/issubclass on an arm class and every use of Robot.is_paper_arm."""
    out = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id in ("isinstance", "issubclass")
                and len(node.args) == 2 and names_in(node.args[1]) & ARM_CLASSES):
            out.append((node.lineno, f"{node.func.id}(..., {ast.unparse(node.args[1])})"))
        elif isinstance(node, ast.Attribute) and node.attr == "is_paper_arm":
            out.append((node.lineno, ast.unparse(node)))
    return out


def test_no_branch_on_the_arm_type_outside_robots():
    found = []
    for tree_name in SCANNED:
        for path in sorted((ROOT / tree_name).rglob("*.py")):
            if any(path == own or own in path.parents for own in OWN_TYPES):
                continue
            found += [f"{path.relative_to(ROOT)}:{line}: {what}"
                      for line, what in type_branches(ast.parse(path.read_text(), str(path)))]
    assert not found, "branches on the arm's type (say the fact on the arm or the Robot instead):\n" + "\n".join(found)


def test_no_arm_type_question_even_inside_robots():
    # Robot.closed_loop builds every arm's loop the same way (the controller registry): nothing asks "is this the
    # paper's arm?" any more, robots/ included.
    uses = []
    for path in (ROOT / "sfftac_jax").rglob("*.py"):
        uses += [f"{path.relative_to(ROOT)}:{line}" for line, what in type_branches(ast.parse(path.read_text()))
                 if what.endswith("is_paper_arm")]
    assert not uses, f"is_paper_arm asked on {uses}"


def test_no_private_library_names():
    # equinox.internal and diffrax's private modules change without notice between releases.
    found = []
    for folder in ("sfftac_jax", "tuning", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                    names = [f"{node.value.id}.{node.attr}"]
                for name in names:
                    parts = name.split(".")
                    if parts[0] in ("equinox", "eqx") and "internal" in parts:
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {name}")
                    if parts[0] == "diffrax" and any(p.startswith("_") for p in parts[1:]):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {name}")
    assert not found, "private library names:\n" + "\n".join(found)
