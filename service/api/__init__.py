"""The HTTP shell: app factory, routes, schemas, errors, dependencies, middleware and logs."""
