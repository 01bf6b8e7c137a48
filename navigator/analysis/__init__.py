"""analysis: the paper's tracking error on recordings, figures and the `analyze` command."""
