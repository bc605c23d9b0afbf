"""One module per ``twincell`` verb (``add_parser(sub)`` and ``run(args)``), and the options several
verbs share (``options``). Only ``twincell.cli`` imports these; the libraries never do."""
