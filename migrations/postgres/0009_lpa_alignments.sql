-- The lpa alignment method (local Procrustes analysis): the method CHECK gains 'lpa'.
ALTER TABLE alignments DROP CONSTRAINT alignments_method_check;
ALTER TABLE alignments ADD CONSTRAINT alignments_method_check
    CHECK (method IN ('direct', 'rough', 'bounded', 'sparse', 'rough-bounded', 'lpa'));
