"""train.py with the CPU split into N logical TensorFlow devices first (for
the --distribute test): ``python split_cpu_train.py N <train.py flags>``."""

import sys

import tensorflow as tf

if __name__ == "__main__":
    count = int(sys.argv[1])
    cpu = tf.config.list_physical_devices("CPU")[0]
    tf.config.set_logical_device_configuration(
        cpu, [tf.config.LogicalDeviceConfiguration() for _ in range(count)])
    from epi_orm_keras.commands.train import main

    sys.exit(main(sys.argv[2:]))
