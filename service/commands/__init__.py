"""The ``lognn`` subcommands that run the service and train models (``serve``, ``train``,
``trainer``, ``replicas``) and the loopback balancer ``replicas`` starts."""
