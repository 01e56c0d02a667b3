"""`sai-console review`: browse, replay and label recorded episodes in the browser."""
