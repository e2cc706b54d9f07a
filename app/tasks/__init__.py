"""The asyncio tasks of the flight process: one loop per concern."""
