# An example of a soup read from raw LIBERO HDF5 task files (50 demos per file in the real
# release) instead of the RLDS `_no_noops` builds. The raw frames are upside down, so the
# libero transform is asked to rotate them. `make demo` writes a twin of one task file.
name: libero_raw
chunk_length: 20
image_size: [224, 224]
datasets:
  - name: libero_kitchen_scene3
    weight: 1
    source:
      format: libero_hdf5
      path: "${DATA_ROOT:-data/demo}/libero_hdf5/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5"
    robot_type: Franka Panda
    action_space: eef_delta
    control_hz: 20
    standardize: libero
    transform_options: {flip_images: true}
    images: {primary: obs/agentview_rgb, wrist: obs/eye_in_hand_rgb}
    proprio: obs/ee_states
    language: language_instruction
    action: actions
