"""User studies with people (paper §4): plan, protocol, data, report; ``--device sim`` is the dry run."""
