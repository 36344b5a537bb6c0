"""The core of the service: settings, database, file store, broker, security and its one error."""
