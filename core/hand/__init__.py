"""The hand model: MANO layer and loader (real pickles or the bundled hand), contact anchors."""
