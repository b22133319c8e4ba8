"""The ``prowam`` command line (installed as ``prowam_cli``). Only this package prints."""
