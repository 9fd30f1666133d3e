"""Surface regularizers (STARS-GS step 6): opacity binarization and depth variance."""
