# The runtime keys every observation has (scarlib.config.schema.ObservationConfig): how the aggregate engine runs
# the program (docs/asynchrony.md). These values are the lock-step engine over a perfect channel, bit-identical to
# an engine without the options. Each observation's YAML extends it after the schema (`- /observation_common@_here_`).
clock_period: 1         # engine rounds between a device's firings (an agent acts on the env steps its device fires)
clock_jitter: 0         # each interval is the period plus a uniform integer in [-jitter, jitter] (at least 1)
fire_prob: 1.0          # probability that a device fires at its tick
message_loss: 0.0       # probability that a link's message of a round is lost
message_delay: 0        # rounds a message is late
message_max_age: null   # rounds a received value is used (the arrival round included); null: until replaced
