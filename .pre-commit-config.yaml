# pre-commit hooks (https://pre-commit.com): `pip install pre-commit && pre-commit install`.
# Every hook runs the tool installed in the project's environment (`make test` installs ruff and
# mypy into .venv; activate it, or put .venv/bin on PATH), so the versions match what the tests use.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      # mypy over the whole library, as tests/test_lint.py runs it (its config: pyproject.toml)
      - id: mypy
        name: mypy
        entry: mypy hil
        language: system
        pass_filenames: false
        files: ^hil/
        require_serial: true
