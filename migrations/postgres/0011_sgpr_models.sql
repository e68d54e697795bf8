-- The sgpr model kind (the variational sparse GP): the kind CHECK gains 'sgpr'.
ALTER TABLE models DROP CONSTRAINT models_kind_check;
ALTER TABLE models ADD CONSTRAINT models_kind_check CHECK (kind IN ('exact', 'sogp', 'sgpr'));
