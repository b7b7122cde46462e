"""Helpers shared by the tests: config composition, data and run writers, a PostgreSQL server, a stand-in task."""
