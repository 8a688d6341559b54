"""Work that joins both sides in one place: demonstrations, the demo, experiments and the local process stack."""
