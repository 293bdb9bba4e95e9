"""Floor 3: the model, the pure controller step, tracker, supervisor and asyncio runtime."""
