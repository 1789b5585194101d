"""The one progress bar: ``enabled=False`` prints nothing; no other module creates a tqdm bar."""
import ast
from pathlib import Path

from mast3r_sfm_dpp.core.progress import progress_bar

REPO = Path(__file__).resolve().parents[3]


def test_disabled_bar_prints_nothing_and_still_iterates(capsys):
    assert list(progress_bar(range(3), enabled=False, desc="quiet")) == [0, 1, 2]
    with progress_bar(total=3, enabled=False, desc="quiet manual") as bar:
        bar.update(3)
    assert capsys.readouterr().err == ""
    assert list(progress_bar(range(3), desc="shown")) == [0, 1, 2]
    assert "shown" in capsys.readouterr().err


def test_tqdm_is_imported_by_the_progress_module_only():
    users = []
    for package in ("backbone", "heads", "mast3r_sfm_dpp"):
        for path in sorted((REPO / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                if any(n == "tqdm" or n.startswith("tqdm.") for n in names):
                    users.append(str(path.relative_to(REPO)))
    assert users == ["backbone/progress.py"]
