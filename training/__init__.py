"""What builds the models lipstream ships: the speech corpus and its phone truth, the
synthesiser wrappers and augmentation that make the training speech, and the trainers.

    python -m training.visemes     # service/lipstream/data/viseme_model.json
    python -m training.closures    # service/lipstream/data/labial_model.json
    python -m training.speech --list

Run from the repository root, like the benchmarks. The layers: ``bench`` imports
``training``, ``training`` imports ``lipstream``, never the other way (``pyproject.toml``,
``[tool.importlinter]``); neither is part of the installed package.
"""
