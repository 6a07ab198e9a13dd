// Microphone capture on the audio thread: hands each render quantum (128 mono samples at the
// context's rate) to the page, which batches them into 100 ms PCM messages for /v1/stream.
class CaptureProcessor extends AudioWorkletProcessor {
  process(inputs) {
    const channel = inputs[0] && inputs[0][0];
    if (channel && channel.length) this.port.postMessage(channel.slice(0));
    return true;
  }
}
registerProcessor("capture", CaptureProcessor);
