"""The TubeWatch service, in layers that import downwards only.

api/       the HTTP edge: the app factory, dependency aliases, thin routes
services/  what the routes do: tubes, scans (add_scan), uploads, comparisons, stream, reports
alarms/    alarm models, schemas and rules, and the webhooks that announce them
core/      one Settings, the database, the file store, the broker, security, ServiceError
models.py, schemas.py: the service's tables and its request/response schemas
"""
