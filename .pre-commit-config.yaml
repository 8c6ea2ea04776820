# pre-commit hooks (https://pre-commit.com): `pip install pre-commit && pre-commit install`,
# then ruff checks the staged Python files at every commit; `pre-commit run --all-files`
# checks the whole tree. The rules are pyproject.toml's [tool.ruff] (line length 100).
# rev: the ruff release the hook installs; keep it at the ruff of the test extra
# (`pre-commit autoupdate` moves it to the newest).
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
