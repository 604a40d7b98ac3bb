"""The flight runtime: the asyncio executor, one agent per vehicle, the phases and failsafes."""
