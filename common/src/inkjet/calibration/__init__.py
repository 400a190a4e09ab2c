"""The model fitted to a printer: the fit and its adaptation while printing, and how well
the model predicts each scanned layer."""
