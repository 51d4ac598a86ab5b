"""The classical peers: DMDc, EDMDc, bilinear EDMD (each also re-lifting), and persistence."""

from tcblran_jax.peers.fit import PEERS, fit_bilinear_edmd, fit_dmdc, fit_edmdc, fit_persistence
from tcblran_jax.peers.models import (BilinearEDMDModel, DMDcModel, EDMDcModel, Model, PersistenceModel, dmdc_operators,
                                      monomial_dictionary, n_dictionary_terms, predict)

__all__ = [
    "PEERS", "BilinearEDMDModel", "DMDcModel", "EDMDcModel", "Model", "PersistenceModel", "dmdc_operators",
    "fit_bilinear_edmd", "fit_dmdc", "fit_edmdc", "fit_persistence", "monomial_dictionary", "n_dictionary_terms",
    "predict",
]
