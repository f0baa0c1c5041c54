"""Operations on a running loop: the main job, the smoke and soak runs, the status table, recordings."""
