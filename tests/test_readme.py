import re
from pathlib import Path


def test_readme_python_example_runs():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert tuple(namespace["rho"].shape) == (8,)


def test_readme_quick_start_has_exactly_two_commands():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", text, re.S).group(1)
    commands = [line for line in block.splitlines() if line.strip() and not line.startswith("#")]
    assert len(commands) == 2
    assert "dscrl quickstart" in commands[0] and "pytest" in commands[1]
    assert commands[1].split("&& ", 1)[1] in (Path(__file__).parents[1] / ".ci" / "run").read_text()


def test_generated_tables_in_the_docs_are_their_markdown_files():
    root = Path(__file__).parents[1]
    blocks = 0
    for doc in ("README.md", "docs/results.md"):
        text = (root / doc).read_text()
        for match in re.finditer(r"<!-- BEGIN GENERATED: (\S+\.md)[^>]*-->(.*?)<!-- END GENERATED -->", text, re.S):
            source, block = root / match.group(1), match.group(2)
            blocks += 1
            if source.exists():  # a table not generated yet has an empty block
                assert source.read_text().strip() in block, f"{doc}: the block of {match.group(1)} differs from it"
            else:
                assert not block.strip(), f"{doc}: a block for {match.group(1)}, which does not exist"
    assert blocks >= 2


def test_published_markdown_tables_are_generated_from_their_json_rows():
    import json

    from dscrl import reproduce

    build = {"table1": reproduce.table1_markdown, "ablation": reproduce.ablation_markdown,
             "table3": reproduce.table3_markdown, "fig4": reproduce.fig4_markdown, "milp": reproduce.milp_markdown}
    published = sorted((Path(__file__).parents[1] / "docs" / "results").glob("*_*.json"))
    checked = 0
    for rows_file in published:
        table = rows_file.stem.split("_")[0]
        if table not in build:
            continue
        markdown = rows_file.with_suffix(".md")
        assert markdown.exists(), f"{rows_file.name} has no markdown beside it"
        assert build[table](json.loads(rows_file.read_text())) == markdown.read_text(), \
            f"{markdown.name} is not what its JSON rows generate"
        checked += 1
    assert checked >= 2
