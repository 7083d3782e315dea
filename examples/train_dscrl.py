"""Co-learning recipe (paper section 4-C): ``python examples/train_dscrl.py --help``.

The recipe itself is one top-to-bottom file, ``dscrl/recipes/colearn.py``, shipped inside the
package so that the ``dscrl train`` command runs the very same code; this script runs it.
"""

from dscrl.recipes.colearn import main, parse_config

if __name__ == "__main__":
    main(parse_config())
