"""The HTTP edge of the service: ``create_app``, dependencies, one module of routes a resource."""
