"""The package's import graph points one way: no module imports one above it."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "epi_orm_keras"

LAYERS = (
    ("errors", "keras_fixes"),                        # the base of every project error; Keras' defects
    ("hci", "plan", "fields", "layers", "locks", "progress",   # facts, the execution plan,
     "memory"),                                       # field rules, memory checks
    ("config", "cli", "backends"),                    # settings and defaults; flags; Keras' start
    ("formats",),                                     # PFM, parameters.cfg, atomic writes
    ("lightfield", "metrics", "submission", "presets",  # files, scores, the zip, presets,
     "published", "geometry", "map_files",            # others' maps, depth, map files,
     "output_folder"),                                # what evaluate may write
    ("data_folder",),                                 # the dataset folder, scenes by name
    ("epi", "refocus", "symmetry", "teacher",         # patches, EPIR, the 8 symmetries,
     "toolkit"),                                      # teacher labels, the toolkit's metrics
    ("synthetic", "figures", "reports"),               # scenes made; evaluation figures, tables
    ("sources",),
    ("cache",),
    ("sampling", "model", "optimizer"),
    ("weights", "inference"),
    ("evaluation", "run_folder", "prediction"),
    ("validation", "callbacks", "comparison"),
    ("training",),
)
"""Modules from the bottom up; a module may import those of lower layers only."""


def _package_imports(path: Path) -> set:
    """Names of the package modules that ``path`` imports (anywhere in the file)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                names.add(node.module.split(".")[0])
            else:
                names.update(alias.name for alias in node.names)
        if isinstance(node, ast.ImportFrom) and node.module and \
                node.module.startswith("epi_orm_keras."):
            names.add(node.module.split(".")[1])
    return names


def test_imports_point_down_only():
    rank = {name: i for i, layer in enumerate(LAYERS) for name in layer}
    modules = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")
    assert sorted(rank) == modules, "LAYERS must list every module"
    upward = [(module, imported) for module in modules
              for imported in _package_imports(PACKAGE / f"{module}.py")
              if rank[imported] >= rank[module]]
    assert upward == []


def test_no_module_shadows_the_standard_library():
    import sys

    shadowing = [p.stem for p in PACKAGE.glob("*.py") if p.stem in sys.stdlib_module_names]
    assert shadowing == []


def _imports_anywhere(path: Path) -> set:
    """Every top-level module name ``path`` imports (absolute imports)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_the_core_imports_no_experiment():
    """Neither the package nor the two CLIs import experiments/: a study plugs
    in from above (training.TrainingHooks, evaluate.main(scene_model=...))."""
    root = PACKAGE.parent
    files = sorted(PACKAGE.glob("**/*.py")) + [root / "train.py", root / "evaluate.py"]
    assert [p.name for p in files if "experiments" in _imports_anywhere(p)] == []


def test_inference_imports_nothing_of_training():
    """Predicting pulls in no trainer: inference and what it imports (to the
    bottom) reach none of sampling, training, validation, run_folder, cache."""
    seen, todo = set(), ["inference"]
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        todo += sorted(_package_imports(PACKAGE / f"{module}.py"))
    assert seen & {"sampling", "training", "validation", "run_folder", "cache", "callbacks",
                   "optimizer"} == set()
