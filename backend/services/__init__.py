"""What the service does, one module per domain; routes call one function here."""
