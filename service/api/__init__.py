"""The HTTP layer: schemas, routes, errors, middleware and logs of the service."""
