"""dscrl.recipes: the training recipes behind the `dscrl` command (CleanRL-style single files)."""
