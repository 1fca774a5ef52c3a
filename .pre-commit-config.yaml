# Hooks that run the tools of the active virtual environment (pip install -e '.[test]'):
# `language: system` installs nothing, so a commit never downloads anything.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy
        # the packages and options are in pyproject.toml's [tool.mypy]: the whole of them is
        # checked (one module's types depend on the others'), from .mypy_cache after the first run
        entry: mypy
        language: system
        files: ^(hilctl|virtual_env|drivers|protocols)/.*\.pyi?$
        pass_filenames: false
