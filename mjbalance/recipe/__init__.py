"""One recipe for the shipped data: ``mjbalance tables build``.

``config`` says what is built (``RecipeConfig``; ``SHIPPED_RECIPE`` is the shipped data's), ``stages`` how each
piece is made, ``build`` runs the stages in dependency order into one data folder, resumably, and records how long
each took. Every stage runs in a fresh process whose data folder (``constants.DATA_DIR``) is the one being built, so
each stage reads what the stages before it wrote, exactly as the installed package reads its shipped data.
"""
