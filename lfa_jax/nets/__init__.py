"""The networks: the stride-2 convolution layers and LFA's encoder, decoder, predictor, actor and critic."""
