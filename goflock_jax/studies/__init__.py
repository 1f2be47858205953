"""The paper's studies: the sweep-file runner (`sweep`), the results page (`report`) and the
pillar-field gap analysis (`pillars_gaps`)."""
