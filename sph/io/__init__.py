"""Output: VTK particle frames, the .pvd/.series indices ParaView reads, summaries, checkpoints."""
