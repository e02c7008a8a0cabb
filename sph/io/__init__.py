"""Output: VTK particle frames, the .pvd/.series indices ParaView reads, summaries, checkpoints, and the
run folder that holds them (run_folder.py: the file names and the one reader)."""
