"""The ``lognn`` subcommands that run the service and train models (``serve``, ``train``)."""
