# The battery on real day-ahead prices (rl4eng/plants/battery_market/). Every parameter and its
# default come from the env class; `python -m rl4eng.evaluate env=battery_market --cfg job` prints
# them all. E.g. env.region=ES, env.price_info=day_ahead, env.prices_csv=my_prices.csv.
# Training runs on env.split (train: 2020-2022), periodic evaluations on the validation split
# (2023), the final table on the test split (2024). Optional features: env.forecast_features=true
# (past: the train-split ridge forecast of the next 23 h), env.window_features=true (rank, min,
# max, mean of the last and next 24 h). A price file's outliers are an error unless
# env.price_outliers=clip|keep; a training run records the file's sha256 (env.prices_sha256).
defaults:
  - battery_market_schema
  - _self_
