from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class CofactParams(_message.Message):
    __slots__ = ("mode", "gamma", "beta", "seed", "rtc")
    MODE_FIELD_NUMBER: _ClassVar[int]
    GAMMA_FIELD_NUMBER: _ClassVar[int]
    BETA_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RTC_FIELD_NUMBER: _ClassVar[int]
    mode: str
    gamma: float
    beta: float
    seed: int
    rtc: RTCInputs
    def __init__(self, mode: _Optional[str] = ..., gamma: _Optional[float] = ..., beta: _Optional[float] = ..., seed: _Optional[int] = ..., rtc: _Optional[_Union[RTCInputs, _Mapping]] = ...) -> None: ...

class RTCInputs(_message.Message):
    __slots__ = ("prefix_actions", "delay", "horizon")
    PREFIX_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    DELAY_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    prefix_actions: Tensor
    delay: int
    horizon: int
    def __init__(self, prefix_actions: _Optional[_Union[Tensor, _Mapping]] = ..., delay: _Optional[int] = ..., horizon: _Optional[int] = ...) -> None: ...

class InferRequest(_message.Message):
    __slots__ = ("observation", "prompt", "cofact", "request_id")
    class ObservationEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    COFACT_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    observation: _containers.MessageMap[str, Tensor]
    prompt: str
    cofact: CofactParams
    request_id: str
    def __init__(self, observation: _Optional[_Mapping[str, Tensor]] = ..., prompt: _Optional[str] = ..., cofact: _Optional[_Union[CofactParams, _Mapping]] = ..., request_id: _Optional[str] = ...) -> None: ...

class ServerTiming(_message.Message):
    __slots__ = ("queue_ms", "infer_ms", "total_ms", "batch_size")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    INFER_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    infer_ms: float
    total_ms: float
    batch_size: int
    def __init__(self, queue_ms: _Optional[float] = ..., infer_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_size: _Optional[int] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...

class InferResponse(_message.Message):
    __slots__ = ("actions", "error", "server_timing", "request_id", "applied")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    SERVER_TIMING_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    APPLIED_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    error: Error
    server_timing: ServerTiming
    request_id: str
    applied: CofactParams
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., server_timing: _Optional[_Union[ServerTiming, _Mapping]] = ..., request_id: _Optional[str] = ..., applied: _Optional[_Union[CofactParams, _Mapping]] = ...) -> None: ...

class MetadataRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Metadata(_message.Message):
    __slots__ = ("policy_type", "action_dim", "chunk_size", "state_dim", "observation_keys", "defaults", "json")
    class ObservationKeysEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    POLICY_TYPE_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    CHUNK_SIZE_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_KEYS_FIELD_NUMBER: _ClassVar[int]
    DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    JSON_FIELD_NUMBER: _ClassVar[int]
    policy_type: str
    action_dim: int
    chunk_size: int
    state_dim: int
    observation_keys: _containers.ScalarMap[str, str]
    defaults: CofactParams
    json: str
    def __init__(self, policy_type: _Optional[str] = ..., action_dim: _Optional[int] = ..., chunk_size: _Optional[int] = ..., state_dim: _Optional[int] = ..., observation_keys: _Optional[_Mapping[str, str]] = ..., defaults: _Optional[_Union[CofactParams, _Mapping]] = ..., json: _Optional[str] = ...) -> None: ...
