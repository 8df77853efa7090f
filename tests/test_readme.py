"""The README opens with the two commands, and CI runs the README's test command verbatim."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _shell_blocks(text: str) -> list[str]:
    blocks, inside, current = [], False, []
    for line in text.splitlines():
        if line.startswith("```"):
            if inside:
                blocks.append("\n".join(current).strip())
                current = []
            inside = not inside
            continue
        if inside:
            current.append(line)
    return blocks


def test_readme_opens_with_demo_then_test_command() -> None:
    blocks = _shell_blocks((ROOT / "README.md").read_text())
    demo, tests = blocks[0], blocks[1]
    assert "pip install" in demo and "coneguard demo" in demo
    assert "pip install" in tests and "pytest" in tests


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    test_command = _shell_blocks((ROOT / "README.md").read_text())[1]
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines


def test_readme_config_reference_is_the_schema() -> None:
    """Every config key, unit and default in the README comes from the schema itself."""
    import re

    from mission.config import schema_markdown

    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- config-reference:begin -->")[1].split("<!-- config-reference:end -->")[0].strip()
    generated = re.sub(r"^### ", "#### ", schema_markdown(), flags=re.M).strip()
    assert block == generated, "README config reference is stale: regenerate it with python -m mission.config --markdown"
