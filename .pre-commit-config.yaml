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
      # The tree does not pass mypy yet, so this hook runs only when asked:
      #   pre-commit run --hook-stage manual mypy --all-files
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types_or: [python, pyi]
        require_serial: true
        stages: [manual]
