"""The foundation every layer builds on: records, the topic catalogue, the clock, the Bus,
the exception family and backoff. It imports nothing else of the project."""
