"""World models (operators): FNO, MLP and LSTM over (state, action) histories."""
